"""Experiment grids: many (policy, seed) runs of one build trained as one stacked model.

:func:`fit_many` trains R runs in lockstep: one :class:`train.cql.CQL` with R stacked runs, one
batch ``(R, B, ...)`` and one update per step for all of them. Each run is the run that
:func:`train.loop.fit` would train alone with the same policy and seed, to fp32 tolerance:

============================  ========================================================
random stream of run r        seeded as in ``fit`` with ``config.seed = jobs[r].seed``
============================  ========================================================
network initialisation        ``torch.Generator().manual_seed(seed)`` (``CQL`` run r)
action noise                  ``CQL``'s per-run noise generator (``_noise_seed(seed)``)
batch sampling                its own ``StratifiedSampler`` seeded ``derive_seed(seed, 1)``
evaluation episodes           the build's evaluation seed (the same for every run)
============================  ========================================================

Each run writes its own run folder exactly as ``fit`` does (config.json with its own seed,
run.json, checkpoint.pt holding an R=1 model state, metrics.jsonl, eval.json, critic/,
curves.png), so ``train eval RUN_DIR``, ``fit(..., resume=True)`` on one run, and the compare
tools work on it. Runs of the same policy share the loaded rows (one read of the parquet files
and one copy of the row tensors per policy); each run keeps its own row weights.

Resume: every run continues from its own checkpoint; runs without one start at step 0. All
runs must be at the same step, otherwise :func:`fit_many` refuses (bring the runs that are
behind to the common step first, e.g. ``fit_many`` over those runs with ``steps`` set to it).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.checkpoint import export_critic, load_checkpoint
from train.config import ConfigError, TrainConfig, TrainError, save_config
from train.cql import CQL, Batch
from train.data import Dataset, StratifiedSampler, apply_round, latest_round, load_dataset
from train.loop import (
    FitResult,
    RescoreHook,
    _check_resumable,
    _progress_bar,
    _write_json,
    append_metrics,
    derive_seed,
    evaluation_seed,
    finish_run,
    make_sampler,
    model_policy,
    record_evaluation,
    relabel_rescore_hook,
    run_updates,
    save_run_checkpoint,
    train_row,
    truncate_metrics,
)

HookFactory = Callable[[Path, str, Path], RescoreHook]
RESCORED_KINDS = ("cds", "cuds")  # policy kinds whose weights come from a critic


@dataclass(frozen=True)
class Job:
    """One run of a grid: its sharing policy, its seed and its run folder."""

    policy: str
    seed: int
    run_dir: Path


@dataclass
class _Run:
    """What belongs to one run of the ensemble (everything but the stacked model)."""

    job: Job
    cfg: TrainConfig  # config.json of the run: its seed, its rescoring setting
    dataset: Dataset  # own weights and round; row arrays shared with runs of its policy
    sampler: StratifiedSampler
    hook: RescoreHook | None
    state: dict[str, Any] | None  # checkpoint resumed from
    last_row: dict[str, Any]
    success: dict[str, float] | None = None
    elapsed: float = 0.0  # training seconds of this run (kept across resumes)

    @property
    def metrics_path(self) -> Path:
        return self.job.run_dir / "metrics.jsonl"


def fit_many(
    out_dir: str | Path,
    jobs: Sequence[Job],
    config: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    rescore: bool = False,
    hook_factory: HookFactory | None = None,
) -> list[FitResult]:
    """Train several runs of one build as one stacked model; one result per job, in order.

    Args:
        out_dir: a ``relabel build`` output folder (every job trains on it).
        jobs: the runs; ``config.seed`` is replaced by each job's seed.
        config: trainer config shared by every run.
        resume: continue every run from ``RUN_DIR/checkpoint.pt`` (runs without one start
            fresh); all runs must be at the same step.
        progress: show one rich progress bar for the ensemble.
        rescore: with ``config.rescore_every``, rescore the runs whose policy is cds/cuds
            every ``rescore_every`` steps with their own critic (rounds in RUN_DIR/rounds);
            the other runs never rescore (their config.json says ``rescore_every: 0``).
        hook_factory: ``factory(out_dir, policy, run_dir) -> hook(step, critic_dir)``
            making each rescoring run's hook (default: ``relabel_rescore_hook``).

    Raises:
        TrainError: bad input (no jobs, shared run folders, missing files, incompatible
            checkpoints, runs at different steps, ...).
    """
    out_dir = Path(out_dir)
    jobs = [replace(j, run_dir=Path(j.run_dir)) for j in jobs]
    _check_jobs(jobs)
    if config.rescore_every and not rescore:
        raise ConfigError("rescore_every: set, but rescoring is off (pass rescore=True)")
    factory = hook_factory or relabel_rescore_hook
    states = [_load_state(job, config, resume) for job in jobs]
    steps = {str(job.run_dir): 0 if s is None else int(s["step"]) for job, s in zip(jobs, states, strict=True)}
    if len(set(steps.values())) > 1:
        listed = ", ".join(f"{d}: {s}" for d, s in steps.items())
        raise TrainError(
            f"runs are at different steps ({listed}); resume the runs that are behind to a common step first"
        )
    runs = _make_runs(out_dir, jobs, config, states, rescore, factory)
    for run in runs:
        run.job.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(run.cfg, run.job.run_dir / "config.json")
        doc = {"out_dir": str(out_dir.resolve()), "policy": run.job.policy}
        _write_json(run.job.run_dir / "run.json", doc)
    return _Ensemble(config, runs, progress).run()


def _check_jobs(jobs: list[Job]) -> None:
    if not jobs:
        raise TrainError("jobs: expected at least one run")
    folders = [j.run_dir.resolve() for j in jobs]
    if len(set(folders)) < len(folders):
        raise TrainError("jobs: two runs share a run folder")


def _load_state(job: Job, config: TrainConfig, resume: bool) -> dict[str, Any] | None:
    ckpt_path = job.run_dir / "checkpoint.pt"
    if not ckpt_path.exists():
        return None
    if not resume:
        raise TrainError(f"{ckpt_path}: run exists; pass --resume or use another run dir")
    state = load_checkpoint(ckpt_path, map_location=config.device)
    saved = state["config"]
    # A run that never rescored saved rescore_every 0; any value may be resumed (like fit).
    _check_resumable(config.replace(seed=job.seed), saved, job.run_dir / "config.json")
    if state.get("policy") not in (None, job.policy):
        raise TrainError(f"{ckpt_path}: trained on policy {state['policy']!r}, not {job.policy!r}")
    return state


def _make_runs(
    out_dir: Path,
    jobs: list[Job],
    config: TrainConfig,
    states: list[dict[str, Any] | None],
    rescore: bool,
    factory: HookFactory,
) -> list[_Run]:
    """Per-run datasets and samplers; rows are read once per policy and shared."""
    loaded: dict[str, tuple[Dataset, StratifiedSampler]] = {}
    runs = []
    for job, state in zip(jobs, states, strict=True):
        if job.policy not in loaded:
            dataset = load_dataset(out_dir, job.policy, round=0)
            loaded[job.policy] = (dataset, _sampler(dataset, config, job.seed))
        base, base_sampler = loaded[job.policy]
        kind = base.manifest["policies"][job.policy].get("kind", job.policy)
        rescores = rescore and kind in RESCORED_KINDS
        cfg = config.replace(seed=job.seed, rescore_every=config.rescore_every if rescores else 0)
        # A run that rescores keeps its rounds in its own folder (as fit does with a hook).
        rounds_root = job.run_dir / "rounds" if rescores else None
        dataset = _run_dataset(base, rounds_root)
        chosen = state["round"] if state is not None else latest_round(out_dir, job.policy, dataset.tasks, rounds_root)
        if chosen:
            apply_round(dataset, chosen)
        sampler = _shared_sampler(base_sampler, dataset, job.seed, config)
        hook = factory(out_dir, job.policy, job.run_dir) if rescores else None
        runs.append(_Run(job, cfg, dataset, sampler, hook, state, {}))
    return runs


def _sampler(dataset: Dataset, cfg: TrainConfig, seed: int) -> StratifiedSampler:
    return make_sampler(dataset, cfg, seed)  # seeded exactly as fit seeds its sampler


def _run_dataset(base: Dataset, rounds_root: Path | None) -> Dataset:
    """A run's view of a loaded policy: own weights and round, row arrays shared."""
    rows = [replace(r, weights=r.file_weights.copy()) for r in base.rows]
    return replace(base, rows=rows, round=0, rounds_root=rounds_root)


def _shared_sampler(base: StratifiedSampler, dataset: Dataset, seed: int, cfg: TrainConfig) -> StratifiedSampler:
    """A sampler sharing ``base``'s row tensors, with its own generator and weights.

    Every field of a sampler but its generator and weights depends only on the rows and the
    config, which runs of one policy have in common.
    """
    sampler = copy.copy(base)
    sampler.generator = torch.Generator(sampler.device).manual_seed(derive_seed(seed, 1))
    sampler.set_weights(dataset)
    return sampler


class _Ensemble:
    """The training loop of :func:`fit_many` (same order of work as ``fit``'s)."""

    def __init__(self, cfg: TrainConfig, runs: list[_Run], progress: bool) -> None:
        self.cfg, self.runs, self.progress = cfg, runs, progress
        first = runs[0].dataset
        seeds = [run.job.seed for run in runs]
        self.model = CQL(cfg, first.obs_dim, first.act_dim, len(first.tasks), len(runs), seeds)
        if cfg.target_clip:
            bounds = [run.sampler.return_bounds(cfg.discount) for run in runs]
            self.model.set_target_bounds([b[0] for b in bounds], [b[1] for b in bounds])
        self.step = 0
        self.evaluator: Any = None
        if any(run.state is not None for run in runs):
            self._restore()
        else:
            for run in runs:
                run.metrics_path.unlink(missing_ok=True)  # left by a run killed before a checkpoint

    def _restore(self) -> None:
        fresh = [r.state["model"] if r.state else self.model.run_state_dict(i) for i, r in enumerate(self.runs)]
        self.model.load_run_states(fresh)
        for run in self.runs:
            if run.state is None:
                continue
            run.sampler.load_state(run.state["sampler"].cpu())
            run.success, run.last_row = run.state["success"], run.state["last_row"]
            self.step, run.elapsed = int(run.state["step"]), float(run.state["elapsed"])
            truncate_metrics(run.metrics_path, self.step)

    def checkpoint(self) -> None:
        for i, run in enumerate(self.runs):
            save_run_checkpoint(
                run.job.run_dir, run.cfg, run.dataset, self.step, run.elapsed,
                self.model.run_state_dict(i), run.sampler.state(), run.success, run.last_row,
            )  # fmt: skip

    def run(self) -> list[FitResult]:
        for run in self.runs:
            run.metrics_path.touch()
        bar = _progress_bar(self.progress)
        try:
            with bar if bar is not None else nullcontext():
                run_updates(self, lambda: Batch.stack([run.sampler.sample() for run in self.runs]), bar)
            return self._finish()
        finally:
            if self.evaluator is not None:
                self.evaluator.close()

    def _log_train(self, sums: dict[str, torch.Tensor], count: int, seconds: float) -> None:
        for i, run in enumerate(self.runs):
            run.elapsed += seconds
            row = train_row(self.step, run.dataset.round, sums, count, seconds, run.elapsed, i)
            run.last_row = row
            append_metrics(run.metrics_path, row)

    def _periodic(self) -> None:
        cfg, step = self.cfg, self.step
        final = step == cfg.steps
        if cfg.rescore_every and step % cfg.rescore_every == 0 and not final:
            for i, run in enumerate(self.runs):
                if run.hook is not None:
                    self._rescore(i, run)
        if cfg.eval_episodes and ((cfg.eval_every and step % cfg.eval_every == 0) or final):
            self._evaluate()
        if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and not final:
            self.checkpoint()

    def _rescore(self, index: int, run: _Run) -> None:
        data, critic_dir = run.dataset, run.job.run_dir / "critic"
        export_critic(self.model, index, critic_dir, data.tasks, data.policy, self.step)
        assert run.hook is not None
        run.hook(self.step, critic_dir)
        new_round = latest_round(data.out_dir, data.policy, data.tasks, data.rounds_root)
        apply_round(data, new_round)
        run.sampler.set_weights(data)
        append_metrics(run.metrics_path, {"step": self.step, "event": "rescore", "round": new_round})

    def _evaluate(self) -> None:
        manifest, episodes = self.runs[0].dataset.manifest, self.cfg.eval_episodes
        policies = [model_policy(self.model, i) for i in range(len(self.runs))]
        try:
            if self.evaluator is None:
                from train.evaluate import Evaluator  # lazy: simulators are heavy imports

                self.evaluator = Evaluator(manifest)
            results = self.evaluator.run(policies, episodes, evaluation_seed(manifest))
        except ValueError as err:
            raise TrainError(f"manifest.json: {err}") from None
        for run, success in zip(self.runs, results, strict=True):
            run.success = success
            record_evaluation(run.job.run_dir, self.step, episodes, success)

    def _finish(self) -> list[FitResult]:
        self.checkpoint()
        for i, run in enumerate(self.runs):
            finish_run(self.model, i, run.job.run_dir, run.dataset, self.step)
        return [FitResult(r.job.run_dir, self.step, r.last_row, r.success) for r in self.runs]

    def _info(self) -> str:
        rows = [run.last_row for run in self.runs if run.last_row]
        text = ""
        if rows:
            q_losses = [row["q_loss"] for row in rows]
            text = (
                f"{len(self.runs)} runs {rows[0]['updates_per_s']:.1f} it/s "
                f"q_loss mean {np.mean(q_losses):.3g} [{min(q_losses):.3g}, {max(q_losses):.3g}]"
            )
        successes = [np.mean(list(run.success.values())) for run in self.runs if run.success]
        if successes:
            text += f" success mean {np.mean(successes):.2f}"
        return text
