"""VICE's rescoring rounds (the policy ``vice`` of :mod:`relabel.learned`): per task a classifier
of its own successes' (s, a) against (s, pi(s)) with the trainer's actions pi, whose probability
D(s, a) becomes the reward of the shared rows. :mod:`relabel.rounds` writes and records the round.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from relabel.classifier import fit_classifier
from relabel.errors import OutputError
from relabel.layout import file_batches, read_oracle
from relabel.learned import Vice
from relabel.table import to_matrix


def read_actions(path: Path, task: str, rows: int, act_dim: int) -> np.ndarray:
    """(rows, act_dim) float32 actions of one task from an actions file (``.npz``, one array per
    task name, in the row order of the task's file).

    Raises:
        OutputError: the file, the task or the shape is wrong.
    """
    try:
        with np.load(path) as archive:
            if task not in archive.files:
                raise OutputError(f"{path}: no actions for task {task!r} (has: {', '.join(archive.files)})")
            values = np.asarray(archive[task], dtype=np.float32)
    except (OSError, ValueError) as exc:
        raise OutputError(f"{path}: not a readable .npz actions file ({exc})") from None
    if values.shape != (rows, act_dim):
        raise OutputError(f"{path}: {task}: actions of shape {values.shape}, the task file needs ({rows}, {act_dim})")
    if not np.isfinite(values).all():
        raise OutputError(f"{path}: {task}: actions hold NaN or inf")
    return values


def vice_scorer(out: Path, policy: str, p: Vice, actions: Path, k: int) -> Any:
    """The scorer of VICE round ``k`` (see :mod:`relabel.rounds`): per task, a classifier of its
    reward-1 rows' (s, a) against (s, pi(s)) from ``actions``; round file columns ``reward``
    (own rows as built, shared rows D(s, a)) and ``weight`` (the build's)."""
    def score(i: int, name: str, path: Path, advance: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        cols: dict[str, list[np.ndarray]] = {}
        for batch in file_batches(path, ["obs", "action", "reward", "shared", "weight"]):
            for c, n in zip(batch.columns, batch.schema.names, strict=True):
                value = to_matrix(c) if n in ("obs", "action") else c.to_numpy(zero_copy_only=False)
                cols.setdefault(n, []).append(value)
        obs, act, reward, shared, weight = (np.concatenate(cols[n]) for n in
                                            ("obs", "action", "reward", "shared", "weight"))
        pi = read_actions(actions, name, len(reward), act.shape[1])
        new = reward.astype(np.float32).copy()
        summary: dict[str, Any] = {"positives": int(((~shared) & (reward >= 1)).sum())}
        if summary["positives"] and shared.any():
            rng = np.random.default_rng([p.seed, i, k])
            neg = rng.choice(len(reward), min(p.negatives, len(reward)), replace=False)
            settings = replace(p.settings(i), seed=p.settings(i).seed + k)
            pos = (~shared) & (reward >= 1)
            model = fit_classifier(np.c_[obs[pos], act[pos]], np.c_[obs[neg], pi[neg]], settings)
            new[shared] = model.predict(np.c_[obs[shared], act[shared]])
        if advance is not None:
            advance(len(reward))
        summary.update(_reward_summary(new, shared, read_oracle(out, policy, name)))
        return {"reward": new, "weight": weight.astype(np.float32)}, summary

    return score


def _reward_summary(rewards: np.ndarray, shared: np.ndarray, oracle: np.ndarray | None) -> dict[str, Any]:
    """Mean shared reward and, against the oracle, precision and recall of rewards >= 0.5."""
    s: dict[str, Any] = {"mean_reward_shared": float(rewards[shared].mean()) if shared.any() else None,
                         "precision": None, "recall": None}
    if oracle is not None and shared.any():
        truth, predicted = oracle[shared] > 0, rewards[shared] >= 0.5
        hits = float((truth & predicted).sum())
        s["precision"] = hits / predicted.sum() if predicted.any() else None
        s["recall"] = hits / truth.sum() if truth.any() else None
    return s
