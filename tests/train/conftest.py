"""A tiny fake ``relabel build`` output folder, written with pyarrow as docs/CONTRACTS.md says."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from relabel.contract import FORMAT_VERSION
from relabel.registry import REGISTRY

OBS_DIM, ACT_DIM = 3, 2
# Trainer settings small enough for a test to train in a second (each file sets its steps)
TINY_TRAINER = dict(
    actor_hidden=(16, 16),
    critic_hidden=(16, 16),
    batch_per_task=8,
    n_sampled_actions=3,
    log_every=10,
    eval_every=0,
    eval_episodes=0,
    checkpoint_every=20,
)
TASKS = ["far-corner", "left-middle", "bottom"]
SEGMENT = 10


def _vectors(values: np.ndarray) -> pa.FixedSizeListArray:
    flat = pa.array(values.astype(np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _source_rows(rng: np.random.Generator, task: int, n: int) -> dict[str, np.ndarray]:
    """n rows of one task's own data, cut in segments of SEGMENT steps."""
    step = np.arange(n) % SEGMENT
    terminal = rng.random(n) < 0.05
    timeout = (step == SEGMENT - 1) & ~terminal
    return {
        "obs": rng.normal(size=(n, OBS_DIM)),
        "action": rng.uniform(-1, 1, size=(n, ACT_DIM)),
        "next_obs": rng.normal(size=(n, OBS_DIM)),
        "reward": (rng.random(n) < 0.2).astype(np.float32),
        "terminal": terminal,
        "timeout": timeout,
        "episode": task * 1000 + np.arange(n) // SEGMENT,
        "step": step,
        "row": task * 10_000 + np.arange(n),
    }


def _table(own: dict[str, np.ndarray], shared: list[tuple[int, dict]], task: int) -> pa.Table:
    parts = [(task, own, False)] + [(j, rows, True) for j, rows in shared]
    cols: dict[str, list[np.ndarray]] = {}
    for source, rows, is_shared in parts:
        n = len(rows["reward"])
        extra = {
            "reward": np.zeros(n, np.float32) if is_shared else rows["reward"],
            "weight": np.ones(n, np.float32),
            "shared": np.full(n, is_shared),
            "source_task": np.full(n, source, np.int16),
        }
        for key, value in {**rows, **extra}.items():
            cols.setdefault(key, []).append(value)
    merged = {k: np.concatenate(v) for k, v in cols.items()}
    return pa.table(
        {
            "obs": _vectors(merged["obs"]),
            "action": _vectors(merged["action"]),
            "next_obs": _vectors(merged["next_obs"]),
            "reward": pa.array(merged["reward"], pa.float32()),
            "terminal": pa.array(merged["terminal"], pa.bool_()),
            "timeout": pa.array(merged["timeout"], pa.bool_()),
            "weight": pa.array(merged["weight"], pa.float32()),
            "shared": pa.array(merged["shared"], pa.bool_()),
            "source_task": pa.array(merged["source_task"], pa.int16()),
            "episode": pa.array(merged["episode"], pa.int64()),
            "step": pa.array(merged["step"], pa.int32()),
            "row": pa.array(merged["row"], pa.int64()),
        }
    )


def write_fake_out(root: Path, sizes: tuple[int, ...] = (60, 40, 30), seed: int = 0) -> Path:
    """Write OUT with policies ``none`` and ``uds`` for len(sizes) tasks; returns root."""
    rng = np.random.default_rng(seed)
    tasks = TASKS[: len(sizes)]
    sources = [_source_rows(rng, t, n) for t, n in enumerate(sizes)]
    policies = {}
    for policy in ("none", "uds"):
        (root / policy).mkdir(parents=True, exist_ok=True)
        files, stats = {}, {}
        for t, task in enumerate(tasks):
            shared = [] if policy == "none" else [(j, s) for j, s in enumerate(sources) if j != t]
            table = _table(sources[t], shared, t)
            pq.write_table(table, root / policy / f"{task}.parquet")
            files[task] = f"{policy}/{task}.parquet"
            n_shared = sum(len(s["reward"]) for _, s in shared)
            stats[task] = {
                "rows_own": sizes[t],
                "rows_shared": n_shared,
                "reward_sum_own": float(sources[t]["reward"].sum()),
                "reward_sum_shared": 0.0,
                "oracle_success_shared": None,
            }
        policies[policy] = {
            "kind": policy,
            "facts": REGISTRY[policy].facts(),
            "tasks": stats,
            "files": {"parquet": files, "hdf5": f"{policy}.hdf5"},
            "rounds": [],
        }
    manifest = {
        "format_version": FORMAT_VERSION,
        "tool_version": "0.1.0",
        "spec_hash": "sha256:fake",
        "source_fingerprint": "fake",
        "spec_path": "specs/fake.yaml",
        "spec": {"name": "fake", "tasks": [{"name": t} for t in tasks],
                 "sharing": [{"kind": "none"}, {"kind": "uds"}]},
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "tasks": tasks,
        "source_rows": sum(sizes),
        "source_data": {"generated": True, "note": "fake rows of the train tests"},
        "oracle": False,
        "build_id": f"fake-{seed}",
        "policies": policies,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return record_identity(root)


def record_identity(root: Path) -> Path:
    """Record every task file's identity in the manifest, as a build does (after a test's edit)."""
    from relabel.manifest import file_identity, policy_files

    manifest = json.loads((root / "manifest.json").read_text())
    rels = [rel for policy in manifest["policies"] for rel in policy_files(manifest, policy)]
    manifest["file_identity"] = {rel: file_identity(root / rel) for rel in rels}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return root


def write_round(root: Path, policy: str, round_index: int, seed: int = 0,
                rounds_root: Path | None = None, rows: int | None = None) -> list[np.ndarray]:
    """Random weights for every task of ``policy`` as round ``round_index``, recorded as a rescore
    records it (``rows``: another row count than the task files'); returns them.

    Rounds go to ``root/<policy>/rounds`` or, as a rescoring run writes them, ``rounds_root``.
    """
    from relabel.manifest import ROUND_FILE, read_manifest, round_identity
    from relabel.rounds import commit_round

    manifest = read_manifest(root)
    rng = np.random.default_rng(seed)
    folder = (rounds_root or root / policy / "rounds") / str(round_index)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for task in manifest["tasks"]:
        n = pq.read_metadata(root / policy / f"{task}.parquet").num_rows if rows is None else rows
        weights = rng.random(n).astype(np.float32)
        pq.write_table(pa.table({"weight": weights}), folder / f"{task}.parquet")
        out.append(weights)
    (folder / ROUND_FILE).write_text(json.dumps(round_identity(manifest, policy, round_index)))
    commit_round(root, manifest, policy, {"round": round_index, "build_id": manifest["build_id"], "tasks": {}},
                 rounds_root)
    return out


@pytest.fixture
def fake_out(tmp_path: Path) -> Path:
    """A fresh fake build folder with 3 tasks (60, 40, 30 own rows)."""
    return write_fake_out(tmp_path / "out")


@pytest.fixture
def make_round():
    """``make_round(root, policy, k, seed)``: write random weights as round k (see write_round)."""
    return write_round


@pytest.fixture
def dims() -> tuple[int, int]:
    """(obs_dim, act_dim) of the fake build."""
    return OBS_DIM, ACT_DIM


def tiny_config(base: dict, **changes):
    """A ``cpu``-profile config from ``base`` (e.g. :data:`TINY_TRAINER` plus steps) and changes."""
    from train.config import make_config

    return make_config("cpu", **{"precision": "fp32", **base, **changes})
