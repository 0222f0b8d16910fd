"""The library API: ``build`` a spec into effective datasets, ``read_manifest``, ``inspect``.

The CLI is a thin layer over these functions; everything that validates input lives here.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from relabel import __version__
from relabel.contract import FORMAT_VERSION, shard_paths, write_manifest
from relabel.errors import OutputError
from relabel.eval_env import evaluation_env
from relabel.layout import remove_transitions, write_labels, write_transitions
from relabel.learned import predicted_quality
from relabel.manifest import (  # noqa: F401  (MANIFEST, read_manifest, write_json: the public API)
    MANIFEST,
    TaskSums,
    build_lock,
    file_identity,
    make_folder,
    new_build_id,
    read_manifest,
    write_json,
)
from relabel.policies import Context, TaskPlan
from relabel.registry import policy_kind
from relabel.rewards import Labels, label_context, label_rewards, minimum_rewards, require_oracle
from relabel.sources import load_sources, ungenerated_sources
from relabel.sources.base import SourceData
from relabel.spec import GenerateSource, Spec, load_spec
from relabel.stream import SourceFacts, Stream, open_stream, write_oracle, write_stream
from relabel.table import arrow_array, effective_schema, segment_ends, vectors
from relabel.writers import remove_stale_temps
from relabel.writers.hdf5 import HDF5PolicyFile
from relabel.writers.minari import MinariWriter, minari_id
from relabel.writers.parquet import ParquetWriter

BATCH_ROWS = 262144  # rows per write: large enough for pyarrow's writer, small enough to bound memory

Progress = Callable[[int], None]  # advance by n rows


@dataclass(frozen=True)
class Prepared:
    """A spec with its source read and labelled: everything a plan needs."""

    spec: Spec
    data: SourceData
    tasks: np.ndarray  # (n,) int16
    labels: Labels
    context: Context


def prepare(spec: Spec, download: bool = False, progress: bool = False,
            spec_path: str = "<spec>") -> Prepared:
    """Read the source, split it into tasks and label own rewards."""
    data, tasks = load_sources(spec, download, progress, spec_path)
    labels = label_rewards(spec, data, tasks)
    require_oracle(spec, labels, data.origin)
    ctx = label_context(labels, tasks, minimum_rewards(labels, tasks, len(spec.tasks)), data.columns)
    return Prepared(spec, data, tasks, labels, ctx)


def effective_batches(prep: Prepared, plan: TaskPlan, batch_rows: int = BATCH_ROWS
                      ) -> Iterator[pa.RecordBatch]:
    """Materialize a plan as record batches of the effective schema, in plan order.

    Rows are gathered with ``np.take``, a few times faster than fancy indexing at these shapes.
    """
    cols = prep.data.columns
    ends = segment_ends(plan.rows, np.take(cols.episodes, plan.rows))
    schema = effective_schema(cols.obs.shape[1], cols.actions.shape[1])
    for start in range(0, len(plan.rows), batch_rows):
        sl = slice(start, start + batch_rows)
        rows = plan.rows[sl]
        terminal = plan.terminals[sl]
        timeout = (np.take(cols.timeouts, rows) | ends[sl]) & ~terminal
        yield pa.RecordBatch.from_arrays(
            [
                vectors(np.take(cols.obs, rows, axis=0)),
                vectors(np.take(cols.actions, rows, axis=0)),
                vectors(np.take(cols.next_obs, rows, axis=0)),
                arrow_array(plan.rewards[sl]),
                arrow_array(terminal),
                arrow_array(timeout),
                arrow_array(plan.weights[sl]),
                arrow_array(plan.shared[sl]),
                arrow_array(plan.source_tasks[sl]),
                arrow_array(np.take(cols.episodes, rows)),
                arrow_array(np.take(cols.steps, rows)),
                arrow_array(rows),
            ],
            schema=schema,
        )


def task_stats(prep: Prepared, plan: TaskPlan, task: int) -> dict[str, Any]:
    """Rows own/shared, reward sums, and the true success rate of the shared rows (Table 5)."""
    oracle = prep.labels.oracle
    sums = TaskSums()
    sums.add(plan.shared, plan.rewards, plan.source_tasks, None if oracle is None else oracle[plan.rows, task])
    stats = sums.finish(float(prep.context.reward_min[task]))
    if plan.model is not None:  # a learned reward: how its predicted successes match the oracle
        stats.update(predicted_quality(plan, None if oracle is None else oracle[:, task],
                                       plan.model.meta.get("threshold")))
    return stats


def manifest_header(prep: Prepared, spec_path: str) -> dict[str, Any]:
    cols = prep.data.columns
    return header(prep.spec, spec_path, SourceFacts(prep.data.fingerprint, int(cols.obs.shape[1]),
                                                    int(cols.actions.shape[1]), prep.data.n_rows,
                                                    prep.labels.oracle is not None))


def header(spec: Spec, spec_path: str, facts: SourceFacts) -> dict[str, Any]:
    """The manifest's first part: what was built from what (policies still empty)."""
    return {
        "format_version": FORMAT_VERSION,
        "tool_version": __version__,
        "spec_hash": spec.content_hash(),
        "source_fingerprint": facts.fingerprint,
        "spec_path": spec_path,
        "spec": spec.model_dump(mode="json"),
        "obs_dim": facts.obs_dim,
        "act_dim": facts.act_dim,
        "tasks": spec.task_names,
        "source_rows": facts.rows,
        "source_data": source_data(spec),
        "oracle": facts.oracle,
        "build_id": new_build_id(),
        "policies": {},
    }


def source_data(spec: Spec) -> dict[str, Any]:
    """What the build's rows are, for the manifest and ``inspect``: generated on this machine
    by one of relabel's generators (stand-in data, marked so) or read from a dataset."""
    sources = [spec.source] if spec.source is not None else [t.source for t in spec.tasks if t.source is not None]
    sources += spec.unlabeled or []
    generators = sorted({s.generator for s in sources if isinstance(s, GenerateSource)})
    if not generators:
        kinds = " and ".join(sorted({s.kind for s in sources}))
        return {"generated": False, "note": f"read from {kinds} data"}
    note = (f"generated data: relabel's {', '.join(generators)} generator made this build's rows on this machine; "
            "a stand-in, not a published dataset")
    return {"generated": True, "generators": generators, "note": note}


def build(
    spec: Spec,
    out: str | Path | None = None,
    *,
    spec_path: str = "<spec>",
    dry_run: bool = False,
    download: bool = False,
    progress: Callable[[str, int], Progress] | None = None,
    engine: Any = None,
) -> dict[str, Any]:
    """Materialize every sharing policy of ``spec`` and return the manifest.

    The old manifest is removed first and the new one written last, so a folder with a
    manifest is always complete. With ``dry_run`` nothing is written and the returned manifest
    holds the per-task statistics of what would be written. A spec with ``output.stream`` is
    built shard by shard (:mod:`relabel.stream`), into the same files.

    Args:
        spec: a validated spec.
        out: output folder; defaults to ``spec.output.dir``.
        spec_path: the spec's file name, for messages and the manifest.
        dry_run: plan only.
        download: allow a Minari source to be downloaded.
        progress: ``progress(description, total_rows)`` returns an ``advance(n)`` callable.
        engine: where the units of the build are written (:class:`relabel.engines.Engine`,
            default local); every engine writes the same files (:func:`build_units`).
    """
    from relabel.engines import Engine

    engine = engine or Engine()
    out_dir = Path(out if out is not None else spec.output.dir)
    if dry_run:
        return dry_run_plan(spec, download, spec_path)
    for p in (out_dir, *out_dir.parents):
        if p.exists() and not p.is_dir():  # before reading the source: fail fast
            raise OutputError(f"{out_dir}: output folder: {p} is a file, not a folder")
    # A streamed build reads only where episodes start here; the in-memory one the whole source.
    source = (open_stream(spec, out_dir, download, progress is not None, spec_path) if spec.output.stream
              else prepare(spec, download, progress is not None, spec_path))
    if isinstance(source, Prepared):
        cols = source.data.columns
        check_disk(spec, out_dir, source.data.n_rows, cols.obs.shape[1], cols.actions.shape[1])
    make_folder(out_dir, "output folder")
    with build_lock(out_dir):
        (out_dir / MANIFEST).unlink(missing_ok=True)
        clear_previous_build(out_dir, spec)
        if isinstance(source, Stream):
            facts, transitions, policies = write_stream(source, progress, engine)
            manifest = {**header(spec, spec_path, facts), "layout": "views", "transitions": transitions}
            manifest["policies"] = policies
        else:
            manifest = manifest_header(source, spec_path)
            write_layout(source, out_dir, manifest, engine)
            manifest["policies"] = write_policies(source, out_dir, progress, engine)
        manifest["file_identity"] = {
            rel: file_identity(out_dir / rel) for rel in sorted(written_files(out_dir, manifest))
        }
        manifest = write_manifest(out_dir, manifest)
    return manifest


def check_disk(spec: Spec, out_dir: Path, n_rows: int, obs_dim: int, act_dim: int) -> None:
    """Refuse a build whose files cannot fit on the disk before anything is written.

    The estimate is an upper bound, uncompressed: policy ``none`` writes each source row once,
    every other policy each row once per task; copies write every such row in each format
    (Minari's where its root is), views the transitions once and a label row per such row.
    """
    from relabel.capacity import LABEL_BYTES, disk_problem, row_bytes

    tasks = len(spec.tasks)
    rows = sum(n_rows if p.kind == "none" else tasks * n_rows for p in spec.sharing)
    size = row_bytes(obs_dim, act_dim)
    if spec.output.layout == "views":
        needs = {out_dir: n_rows * size + rows * LABEL_BYTES}
    else:
        here = [f for f in spec.output.formats if f != "minari" or not spec.output.minari_root]
        needs = {out_dir: rows * size * len(here)}
        if "minari" in spec.output.formats and spec.output.minari_root:
            needs[Path(spec.output.minari_root)] = rows * size
    for folder, needed in needs.items():
        problem = disk_problem(folder, needed, f"the build ({rows} rows of {size} bytes)")
        if problem:
            raise OutputError(f"{folder}: {problem}; free space or build elsewhere")


def dry_run_plan(spec: Spec, download: bool, spec_path: str) -> dict[str, Any]:
    """Per-task statistics of what a build would write; a source that is not generated yet is
    not generated (the plan then says so and has no row counts)."""
    pending = ungenerated_sources(spec, spec_path)
    note = None
    if pending:
        names = ", ".join(sorted({s.generator for s in pending}))
        note = (f"the {names} source is not generated yet: a build generates it first; "
                "the dry run leaves it out, so it shows no row counts")
    elif spec.output.stream:  # its source may not fit in memory: the dry run does not read it
        note = "output.stream: the source is read shard by shard only when built, so the dry run shows no row counts"
    if note is not None:
        return {"spec": spec.model_dump(mode="json"), "tasks": spec.task_names, "source_data": source_data(spec),
                "policies": {p.kind: {"kind": p.kind, "tasks": {}} for p in spec.sharing}, "note": note}
    prep = prepare(spec, download, False, spec_path)
    manifest = manifest_header(prep, spec_path)
    for p in spec.sharing:
        entry = policy_kind(p.kind)
        per_task = {name: task_stats(prep, entry.plan(prep.context, i, p), i)
                    for i, name in enumerate(spec.task_names)}
        manifest["policies"][p.kind] = {"kind": p.kind, "facts": entry.facts(), "tasks": per_task}
    return manifest


def clear_previous_build(out_dir: Path, spec: Spec) -> None:
    """Before a build writes: drop what a killed writer left, and the previous build's rounds
    (weights of its rows; this build's rows are in another order)."""
    remove_stale_temps(out_dir, recursive=True)
    if spec.output.minari_root:
        remove_stale_temps(Path(spec.output.minari_root))
    for derived in [*out_dir.glob("*/rounds"), *out_dir.glob("*/oracle"), *out_dir.glob("*/classifiers")]:
        if derived.is_dir():
            shutil.rmtree(derived)


def written_files(out_dir: Path, manifest: dict[str, Any]) -> list[str]:
    """Files under OUT the build wrote, relative to OUT: task Parquet, HDF5 and oracle files."""
    rels = []
    for kind, entry in manifest["policies"].items():
        rels += list(entry["files"]["parquet"].values())
        if "hdf5" in entry["files"]:
            rels.append(entry["files"]["hdf5"])
        rels += [f"{kind}/oracle/{p.name}" for p in sorted((out_dir / kind / "oracle").glob("*.parquet"))]
        for pt in entry["files"].get("classifiers", {}).values():
            rels += [pt, str(Path(pt).with_suffix(".json"))]
    return rels + shard_paths(manifest)


def write_layout(prep: Prepared, out_dir: Path, manifest: dict[str, Any], engine: Any) -> None:
    """views: the transitions once, before any label table; copies: none (drop a views build's)."""
    if prep.spec.output.layout == "views":
        manifest["layout"] = "views"
        manifest["transitions"] = write_transitions(out_dir, prep.data.columns, prep.spec.output.shard_rows, engine)
    else:
        remove_transitions(out_dir)


def build_units(spec: Spec, engine: Any) -> list[tuple[str, tuple[int, ...]]]:
    """The units of work of a build, ``(policy, task indices)``: one task of one policy, except
    on the local engine and when the spec writes HDF5 (a policy's HDF5 file, one group per task,
    has one writer): then a whole policy."""
    tasks = tuple(range(len(spec.task_names)))
    if engine.kind == "local" or "hdf5" in spec.output.formats:
        return [(p.kind, tasks) for p in spec.sharing]
    return [(p.kind, (i,)) for p in spec.sharing for i in tasks]


def write_policies(prep: Prepared, out_dir: Path, progress: Callable[[str, int], Progress] | None,
                   engine: Any) -> dict[str, Any]:
    """Every policy's manifest entry, its units (:func:`build_units`) written by ``engine``:
    locally with row progress bars; on Ray a bar per (policy, task) filled as its unit finishes."""
    units = build_units(prep.spec, engine)
    here = engine.kind == "local"
    parts = engine.map(write_policy, prep, [(kind, out_dir, progress if here else None, tasks)
                                            for kind, tasks in units],
                       done=None if here or progress is None else _unit_bars(progress))
    policies: dict[str, Any] = {}
    for part in parts:  # in unit order: policies in spec order, tasks in task order
        entry = policies.setdefault(part["kind"], {**part, "tasks": {}, "files": {}})
        entry["tasks"].update(part["tasks"])
        for fmt, files in part["files"].items():
            if isinstance(files, dict):
                entry["files"].setdefault(fmt, {}).update(files)
            else:
                entry["files"][fmt] = files
    return policies


def _unit_bars(progress: Callable[[str, int], Progress]) -> Callable[[int, dict[str, Any]], None]:
    def done(i: int, part: dict[str, Any]) -> None:
        for name, stats in part["tasks"].items():
            rows = stats["rows_own"] + stats["rows_shared"]
            progress(f"{part['kind']}/{name}", rows)(rows)

    return done


def write_policy(prep: Prepared, kind: str, out_dir: Path, progress: Callable[[str, int], Progress] | None,
                 tasks: tuple[int, ...] | None = None) -> dict[str, Any]:
    """Plan and write ``tasks`` (default: every task) of one policy in every format of the spec."""
    spec = prep.spec
    h5 = None
    if "hdf5" in spec.output.formats:
        h5 = HDF5PolicyFile(out_dir / f"{kind}.hdf5", {"policy": kind, "spec": spec.name})
    policy, params = policy_kind(kind), spec.policy(kind)
    entry: dict[str, Any] = {"kind": kind, "facts": policy.facts(), "tasks": {}, "files": {"parquet": {}},
                             "rounds": []}
    ctx = replace(prep.context, progress=progress)
    try:
        for i in range(len(spec.task_names)) if tasks is None else tasks:
            name = spec.task_names[i]
            plan = policy.plan(ctx, i, params)
            if plan.model is not None:
                pt, _ = plan.model.save(out_dir / kind / "classifiers" / name)
                entry["files"].setdefault("classifiers", {})[name] = str(pt.relative_to(out_dir))
            advance = progress(f"{kind}/{name}", len(plan.rows)) if progress else None
            if spec.output.layout == "views":
                files = {"parquet": f"{kind}/{name}.labels.parquet"}
                write_labels(out_dir / files["parquet"], prep.data.columns, plan, {"policy": kind, "task": name},
                             advance)
            else:
                files = write_task(prep, kind, name, plan, out_dir, h5, advance)
            for fmt, path in files.items():
                entry["files"].setdefault(fmt, {})[name] = path
            entry["tasks"][name] = task_stats(prep, plan, i)
            if policy.rescored and prep.labels.oracle is not None:
                write_oracle_file(out_dir, kind, name, prep.labels.oracle[plan.rows, i])
        if h5 is not None:
            h5.close()
            entry["files"]["hdf5"] = f"{kind}.hdf5"
    except BaseException:
        if h5 is not None:
            h5.abort()
        raise
    return entry


def write_task(prep: Prepared, kind: str, name: str, plan: TaskPlan, out_dir: Path,
               h5: HDF5PolicyFile | None, advance: Progress | None) -> dict[str, str]:
    """Stream one task's plan into every writer at once; all complete or none published."""
    spec, cols = prep.spec, prep.data.columns
    obs_dim, act_dim = cols.obs.shape[1], cols.actions.shape[1]
    files = {"parquet": f"{kind}/{name}.parquet"}
    writers: list[Any] = [ParquetWriter(out_dir / files["parquet"], effective_schema(obs_dim, act_dim),
                                        {"policy": kind, "task": name})]
    if h5 is not None:
        writers.append(h5.task(name, len(plan.rows), obs_dim, act_dim))
    if "minari" in spec.output.formats:
        # Absolute: minari 0.5 joins a relative root onto itself when it writes a dataset.
        root = Path(spec.output.minari_root or out_dir / "minari").absolute()
        dataset_id = minari_id(spec.name, kind, name)
        env = evaluation_env(spec.model_dump(mode="json"), name)
        writers.append(MinariWriter(root, dataset_id, f"relabel effective dataset {dataset_id}; {env.note}",
                                    env=env.spec))
        files["minari"] = str(root / dataset_id)
    try:
        for batch in effective_batches(prep, plan):
            for w in writers:
                w.write(batch)
            if advance:
                advance(batch.num_rows)
        for w in writers:
            w.close()
    except BaseException:
        for w in writers:
            w.abort()
        raise
    return files


def write_oracle_file(out_dir: Path, kind: str, task: str, oracle: np.ndarray) -> None:
    """Per-row true reward for diagnostics of rescored rounds; never read to make weights."""
    table = pa.table({"oracle_reward": pa.array(oracle.astype(np.float32))})
    write_oracle(out_dir / kind / "oracle" / f"{task}.parquet", table.to_batches())


def rescore(out: str | Path, policy: str, critic: str | Path | None = None, *,
            q_values: str | Path | None = None, round: int | None = None,
            steps: int = 1, progress: Callable[[str, int], Progress] | None = None,
            rounds_dir: str | Path | None = None, engine: Any = None, actions: str | Path | None = None,
            critic_step: int | None = None) -> dict[str, Any]:
    """Score every row of a rescored policy's build and write a round (weights or rewards).

    For cds/cuds the Q-values come from a critic artifact (``critic``) or from a file of
    Q-values that any framework wrote (``q_values``, schema in ``docs/CONTRACTS.md``): exactly
    one of the two. For vice, ``actions`` is a ``.npz`` of the current policy's actions on each
    task's rows (:func:`relabel.vice.read_actions`), and ``critic_step`` the policy's step.
    See :mod:`relabel.scoring` for the weights and :mod:`relabel.rounds` for the files.
    """
    from relabel.rounds import rescore_policy

    return rescore_policy(Path(out), policy, critic, q_values=q_values, round=round, steps=steps,
                          progress=progress, rounds_dir=Path(rounds_dir) if rounds_dir is not None else None,
                          engine=engine, actions=actions, critic_step=critic_step)


def read_rounds(out: str | Path, policy: str, rounds_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """The records of a policy's weight rounds, oldest first: the build's, or those of a training
    run's own rounds folder (``rounds_dir``; empty when it has none yet)."""
    from relabel.rounds import read_rounds as _read_rounds

    return _read_rounds(Path(out), policy, Path(rounds_dir) if rounds_dir is not None else None)


def build_file(spec_path: str | Path, **kwargs: Any) -> dict[str, Any]:
    """``build`` from a spec file path."""
    spec = load_spec(spec_path)
    return build(spec, spec_path=str(spec_path), **kwargs)
