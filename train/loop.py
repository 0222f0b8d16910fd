"""The fit loop: sample, update, log, evaluate, rescore, checkpoint, resume.

Run directory layout::

    RUN_DIR/config.json      resolved TrainConfig
    RUN_DIR/run.json         which build folder and policy the run trains on
    RUN_DIR/checkpoint.pt    latest checkpoint (model, optimiser, RNG states, step, round)
    RUN_DIR/metrics.jsonl    one JSON object per line: training rows and evaluation rows
    RUN_DIR/eval.json        latest evaluation: success per task and average
    RUN_DIR/critic/          critic artifact (critic.pt + critic.json), see docs/CONTRACTS.md
    RUN_DIR/curves.png       losses and success curves

Order of work after update ``s`` (so a checkpoint at ``s`` covers everything logged up to ``s``):
log row, rescoring round, evaluation, checkpoint.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
)

from train.checkpoint import export_critic, load_checkpoint, save_checkpoint
from train.config import ConfigError, TrainConfig, TrainError, save_config
from train.cql import CQL, Batch
from train.data import Dataset, StratifiedSampler, apply_round, latest_round, load_dataset, own_weight_probability

RescoreHook = Callable[[int, Path], None]

# Fields that may change when a run is resumed (everything else must match the checkpoint).
RESUMABLE_CHANGES = {
    "steps", "log_every", "eval_every", "eval_episodes", "checkpoint_every", "rescore_every",
    "device", "precision",
}  # fmt: skip


@dataclass
class FitResult:
    """What :func:`fit` did."""

    run_dir: Path
    steps: int
    metrics: dict[str, float]  # last training row
    success: dict[str, float] | None  # last evaluation, task -> success rate


def run_updates(trainer: Any, sample: Callable[[], Batch], bar: Progress | None) -> None:
    """The update loop ``fit`` and ``fit_many`` share, up to ``trainer.cfg.steps``.

    Per update: sample, update, accumulate metrics; every ``log_every`` updates
    ``trainer._log_train(sums, count, seconds)``; then ``trainer._periodic()`` (rescore,
    evaluate, checkpoint). Ctrl-C checkpoints before it propagates.
    """
    cfg = trainer.cfg
    task = bar.add_task("train", total=cfg.steps, completed=trainer.step, info="") if bar else None
    sums: dict[str, torch.Tensor] = {}
    count, tick = 0, time.perf_counter()
    try:
        while trainer.step < cfg.steps:
            metrics = trainer.model.update(sample())
            trainer.step += 1
            count += 1
            for key, value in metrics.items():
                sums[key] = sums[key] + value if key in sums else value.clone()
            if trainer.step % cfg.log_every == 0 or trainer.step == cfg.steps:
                now = time.perf_counter()
                trainer._log_train(sums, count, now - tick)
                sums, count, tick = {}, 0, now
            trainer._periodic()
            if bar is not None and task is not None:
                bar.update(task, advance=1, info=trainer._info())
    except KeyboardInterrupt:
        trainer.checkpoint()
        raise


def make_sampler(dataset: Dataset, cfg: TrainConfig, seed: int) -> StratifiedSampler:
    """The stratified sampler of a run with seed ``seed`` (stream 1 of the run's seed)."""
    return StratifiedSampler(
        dataset,
        cfg.batch_per_task,
        cfg.shared_fraction,
        own_weight_probability(cfg.weight_own_prob, dataset.manifest, dataset.policy),
        cfg.reward_scale,
        cfg.reward_bias,
        seed=derive_seed(seed, 1),
        device=cfg.device,
    )


def derive_seed(seed: int, stream: int) -> int:
    """Independent seed for one random stream of a run (sampler, evaluation, ...)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1, np.uint64)[0] >> 1)


def fit(
    out_dir: str | Path,
    policy: str,
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    rescore_hook: RescoreHook | None = None,
) -> FitResult:
    """Train one multi-task CQL run on the effective datasets of ``policy``.

    Args:
        out_dir: a ``relabel build`` output folder.
        policy: sharing policy to train on.
        config: trainer config.
        run_dir: where config, checkpoint, metrics, evaluation and critic go.
        resume: continue from ``run_dir/checkpoint.pt`` (a fresh start if there is none).
        progress: show a rich progress bar.
        rescore_hook: ``hook(step, critic_dir)`` called every ``config.rescore_every`` steps
            after exporting the critic; it writes a new weights round into ``out_dir``, which
            the sampler then uses.

    Raises:
        TrainError: bad input (missing files, incompatible checkpoint, ...).
    """
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    state = None
    if ckpt_path.exists():
        if not resume:
            raise TrainError(f"{ckpt_path}: run exists; pass --resume or use another run dir")
        state = load_checkpoint(ckpt_path, map_location=config.device)
        _check_resumable(config, state["config"], run_dir / "config.json")
    if config.rescore_every and rescore_hook is None:
        raise ConfigError("rescore_every: set, but no rescoring hook was given")
    # A run that rescores keeps its rounds in its own folder, so seeds never share weights.
    rounds_root = run_dir / "rounds" if rescore_hook is not None else None
    dataset = load_dataset(out_dir, policy, round=None if state is None else state["round"],
                           rounds_root=rounds_root)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, run_dir / "config.json")
    _write_json(run_dir / "run.json", {"out_dir": str(Path(out_dir).resolve()), "policy": policy})
    trainer = _Trainer(config, dataset, run_dir, progress, rescore_hook)
    if state is not None:
        trainer.restore(state)
    else:
        trainer.metrics_path.unlink(missing_ok=True)  # left by a run killed before a checkpoint
    return trainer.run()


class _Trainer:
    """State of one fit: model, sampler, counters, metric accumulators."""

    def __init__(
        self,
        cfg: TrainConfig,
        dataset: Dataset,
        run_dir: Path,
        progress: bool,
        rescore_hook: RescoreHook | None,
    ) -> None:
        self.cfg, self.dataset, self.run_dir = cfg, dataset, run_dir
        self.progress, self.rescore_hook = progress, rescore_hook
        self.model = CQL(cfg, dataset.obs_dim, dataset.act_dim, len(dataset.tasks), 1, [cfg.seed])
        self.sampler = make_sampler(dataset, cfg, cfg.seed)
        if cfg.target_clip:
            low, high = self.sampler.return_bounds(cfg.discount)
            self.model.set_target_bounds([low], [high])
        self.step, self.elapsed = 0, 0.0
        self.last_row: dict[str, float] = {}
        self.success: dict[str, float] | None = None
        self.metrics_path = run_dir / "metrics.jsonl"

    def restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.sampler.load_state(state["sampler"].cpu())
        self.step, self.elapsed = int(state["step"]), float(state["elapsed"])
        self.success = state["success"]
        self.last_row = state["last_row"]
        truncate_metrics(self.metrics_path, self.step)

    def checkpoint(self) -> None:
        save_run_checkpoint(
            self.run_dir, self.cfg, self.dataset, self.step, self.elapsed,
            self.model.state_dict(), self.sampler.state(), self.success, self.last_row,
        )  # fmt: skip

    def run(self) -> FitResult:
        self.metrics_path.touch()
        bar = _progress_bar(self.progress)
        with bar if bar is not None else nullcontext():
            run_updates(self, lambda: Batch.stack([self.sampler.sample()]), bar)
        return self._finish()

    def _periodic(self) -> None:
        cfg, step = self.cfg, self.step
        final = step == cfg.steps
        if cfg.rescore_every and step % cfg.rescore_every == 0 and not final:
            self._rescore()
        if cfg.eval_episodes and ((cfg.eval_every and step % cfg.eval_every == 0) or final):
            self._evaluate()
        if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and not final:
            self.checkpoint()

    def _finish(self) -> FitResult:
        self.checkpoint()
        finish_run(self.model, 0, self.run_dir, self.dataset, self.step)
        return FitResult(self.run_dir, self.step, self.last_row, self.success)

    def _log_train(self, sums: dict[str, torch.Tensor], count: int, seconds: float) -> None:
        self.elapsed += seconds
        row = train_row(self.step, self.dataset.round, sums, count, seconds, self.elapsed)
        self.last_row = row
        self._append(row)

    def _append(self, row: dict[str, Any]) -> None:
        append_metrics(self.metrics_path, row)

    def _rescore(self) -> None:
        critic_dir = self.run_dir / "critic"
        export_critic(self.model, 0, critic_dir, self.dataset.tasks, self.dataset.policy, self.step)
        assert self.rescore_hook is not None
        self.rescore_hook(self.step, critic_dir)
        new_round = latest_round(self.dataset.out_dir, self.dataset.policy, self.dataset.tasks,
                                 self.dataset.rounds_root)
        apply_round(self.dataset, new_round)
        self.sampler.set_weights(self.dataset)
        self._append({"step": self.step, "event": "rescore", "round": new_round})

    def _evaluate(self) -> None:
        success = evaluate_model(self.model, self.dataset.manifest, self.cfg.eval_episodes)
        self.success = success
        record_evaluation(self.run_dir, self.step, self.cfg.eval_episodes, success)

    def _info(self) -> str:
        row = self.last_row
        text = ""
        if row:
            text = (
                f"{row['updates_per_s']:.1f} it/s q_loss {row['q_loss']:.3g} "
                f"gap {row['cql_gap']:.3g} Q {row['q_mean']:.3g}"
            )
        if self.success:
            text += f" success {np.mean(list(self.success.values())):.2f}"
        return text


# -- pieces of a run shared by :func:`fit` and ``train.ensemble.fit_many`` ---------------------


def train_row(
    step: int,
    round_index: int,
    sums: dict[str, torch.Tensor],
    count: int,
    seconds: float,
    elapsed: float,
    run: int = 0,
) -> dict[str, Any]:
    """The metrics.jsonl training row of run ``run``: metric sums (R,) averaged over ``count``."""
    row: dict[str, Any] = {"step": step, "round": round_index}
    row.update({k: float(v[run].item()) / count for k, v in sums.items()})
    row["updates_per_s"] = count / max(seconds, 1e-9)
    row["elapsed_s"] = elapsed
    return row


def append_metrics(path: Path, row: dict[str, Any]) -> None:
    """Append one row to a metrics.jsonl file."""
    with path.open("a") as fh:
        fh.write(json.dumps(row) + "\n")


def truncate_metrics(path: Path, step: int) -> None:
    """Drop the rows after ``step`` (logged after the checkpoint a run resumes from)."""
    lines = path.read_text().splitlines() if path.exists() else []
    kept = [line + "\n" for line in lines if line.strip() and json.loads(line)["step"] <= step]
    path.write_text("".join(kept))


def record_evaluation(run_dir: Path, step: int, episodes: int, success: dict[str, float]) -> None:
    """Append the evaluation row to metrics.jsonl and write eval.json."""
    average = float(np.mean(list(success.values()))) if success else float("nan")
    row = {"step": step, "success": average}
    row.update({f"success/{task}": value for task, value in success.items()})
    append_metrics(run_dir / "metrics.jsonl", row)
    eval_doc = {"step": step, "episodes": episodes, "average": average}
    _write_json(run_dir / "eval.json", {**eval_doc, "success": success})


def save_run_checkpoint(
    run_dir: Path,
    cfg: TrainConfig,
    dataset: Dataset,
    step: int,
    elapsed: float,
    model_state: dict[str, Any],
    sampler_state: torch.Tensor,
    success: dict[str, float] | None,
    last_row: dict[str, Any],
) -> None:
    """Write RUN_DIR/checkpoint.pt; ``model_state`` is an R=1 model's state dict."""
    payload = {
        "step": step,
        "elapsed": elapsed,
        "round": dataset.round,
        "config": cfg.to_dict(),
        "policy": dataset.policy,
        "tasks": dataset.tasks,
        "model": model_state,
        "sampler": sampler_state,
        "success": success,
        "last_row": last_row,
    }
    save_checkpoint(run_dir / "checkpoint.pt", payload)


def finish_run(model: CQL, run: int, run_dir: Path, dataset: Dataset, step: int) -> None:
    """Export run ``run``'s critic to RUN_DIR/critic and plot RUN_DIR/curves.png."""
    export_critic(model, run, run_dir / "critic", dataset.tasks, dataset.policy, step)
    from train.plots import plot_curves

    plot_curves(read_metrics(run_dir / "metrics.jsonl"), run_dir / "curves.png")


def model_policy(model: CQL, run: int = 0) -> Callable[[np.ndarray, int], np.ndarray]:
    """``policy_fn(obs (N, obs_dim), task_index) -> actions (N, act_dim)`` of one run."""
    runs = slice(run, run + 1)

    def policy_fn(obs: np.ndarray, task_index: int) -> np.ndarray:
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=model.device).unsqueeze(0)
        task = torch.full(obs_t.shape[:2], task_index, dtype=torch.long, device=model.device)
        return model.act(obs_t, task, runs=runs)[0].cpu().numpy()

    return policy_fn


def evaluation_seed(manifest: dict[str, Any]) -> int:
    """The episode seed of a build's evaluation protocol (0 when it names none)."""
    return int((manifest.get("spec", {}).get("evaluation") or {}).get("seed", 0))


def evaluate_model(
    model: CQL, manifest: dict[str, Any], episodes: int, progress: bool = False
) -> dict[str, float]:
    """Success rate per task of run 0 of ``model`` (deterministic actions)."""
    from train import evaluate as evaluation  # lazy: simulators are heavy imports

    seed = evaluation_seed(manifest)
    try:
        return evaluation.evaluate(model_policy(model), manifest, episodes, seed, progress)
    except ValueError as err:
        raise TrainError(f"manifest.json: {err}") from None


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a metrics.jsonl file."""
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _check_resumable(cfg: TrainConfig, saved: dict[str, Any], where: Path) -> None:
    current = cfg.to_dict()
    for f in fields(TrainConfig):
        if f.name in RESUMABLE_CHANGES:
            continue
        if current[f.name] != saved.get(f.name):
            raise ConfigError(
                f"{where}: {f.name}: {current[f.name]!r} differs from the checkpoint's "
                f"{saved.get(f.name)!r}; use another run dir to change it"
            )


def _progress_bar(enabled: bool) -> Progress | None:
    if not enabled:
        return None
    return Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    )


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


def evaluate_run(run_dir: str | Path, episodes: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Evaluate the latest checkpoint of a run; writes and returns ``eval.json``'s content.

    Args:
        run_dir: a folder written by :func:`fit`.
        episodes: episodes per task (default: the run's ``eval_episodes``, else 50).
        progress: show a progress bar.
    """
    from train.config import load_config

    run_dir = Path(run_dir)
    run_path = run_dir / "run.json"
    if not run_path.is_file():
        raise TrainError(f"{run_path}: not found (not a run directory)")
    run = json.loads(run_path.read_text())
    cfg = load_config(run_dir / "config.json")
    state = load_checkpoint(run_dir / "checkpoint.pt", map_location=cfg.device)
    dataset_manifest = _read_manifest(run["out_dir"])
    n_tasks = len(dataset_manifest["tasks"])
    model = CQL(cfg, dataset_manifest["obs_dim"], dataset_manifest["act_dim"], n_tasks, 1)
    model.load_state_dict(state["model"])
    episodes = episodes or cfg.eval_episodes or 50
    success = evaluate_model(model, dataset_manifest, episodes, progress)
    average = float(np.mean(list(success.values()))) if success else float("nan")
    doc = {"step": int(state["step"]), "episodes": episodes, "average": average, "success": success}
    _write_json(run_dir / "eval.json", doc)
    return doc


def relabel_rescore_hook(out_dir: str | Path, policy: str, run_dir: str | Path) -> RescoreHook:
    """Hook that rescores ``policy``'s rows with the exported critic via ``relabel.api``.

    It writes the next weights round into ``RUN_DIR/rounds`` (see ``relabel rescore``);
    :func:`fit` then reloads the weights. The tau running average advances by the number of
    updates since the previous round, also across a resume (the previous round's critic step is
    read back from ``RUN_DIR/rounds/rounds.json``).
    """
    from relabel import api
    from relabel.errors import RelabelError

    try:
        rounds = api.read_rounds(out_dir, policy, Path(run_dir) / "rounds")
    except RelabelError as exc:
        raise TrainError(str(exc)) from None
    last = {"step": int(rounds[-1].get("critic_step") or 0) if rounds else 0}

    def hook(step: int, critic_dir: Path) -> None:
        try:
            api.rescore(out_dir, policy, critic_dir, steps=max(1, step - last["step"]),
                        rounds_dir=Path(run_dir) / "rounds")
        except RelabelError as exc:
            raise TrainError(str(exc)) from None
        last["step"] = step

    return hook


def _read_manifest(out_dir: str | Path) -> dict[str, Any]:
    from train.data import read_manifest

    return read_manifest(out_dir)
