"""Sharing policies: one pure function per policy, from labelled rows to a task's plan.

A plan holds indices, not copies: for task i, the source rows of its effective dataset (own rows,
then shared rows, each in source order) and per row the relabelled reward and terminal, the
weight, the shared flag and the task whose data the row is. Only ``all`` and ``cds`` read oracle
rewards; ``uds`` and ``cuds`` never do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from relabel.errors import SourceError


@dataclass(frozen=True)
class Context:
    """Everything a policy may read. Arrays are never modified.

    Attributes:
        tasks: (n,) int16 task whose data each row is.
        rewards: (n,) float32 own-task reward of each row.
        terminals: (n,) bool own-task terminal of each row.
        oracle: (n, n_tasks) float32 true rewards for every task, or None.
        success_terminates: relabelled terminal = relabelled reward is a success.
        reward_min: (n_tasks,) the UDS reward of each task.
    """

    tasks: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    oracle: np.ndarray | None
    success_terminates: bool
    reward_min: np.ndarray

    @property
    def n_tasks(self) -> int:
        return len(self.reward_min)


@dataclass(frozen=True)
class TaskPlan:
    """One task's effective dataset, as indices into the source plus per-row labels."""

    rows: np.ndarray  # (m,) int64 source row indices: own rows, then shared rows
    rewards: np.ndarray  # (m,) float32
    terminals: np.ndarray  # (m,) bool
    weights: np.ndarray  # (m,) float32
    shared: np.ndarray  # (m,) bool
    source_tasks: np.ndarray  # (m,) int16

    @property
    def n_own(self) -> int:
        return int(len(self.shared) - self.shared.sum())


def _plan(ctx: Context, own: np.ndarray, shared: np.ndarray, shared_rewards: np.ndarray,
          shared_terminals: np.ndarray) -> TaskPlan:
    rows = np.concatenate([own, shared]).astype(np.int64)
    return TaskPlan(
        rows=rows,
        rewards=np.concatenate([ctx.rewards[own], shared_rewards]).astype(np.float32),
        terminals=np.concatenate([ctx.terminals[own], shared_terminals]).astype(bool),
        weights=np.ones(len(rows), dtype=np.float32),
        shared=np.r_[np.zeros(len(own), bool), np.ones(len(shared), bool)],
        source_tasks=ctx.tasks[rows].astype(np.int16),
    )


def _own_and_others(ctx: Context, task: int) -> tuple[np.ndarray, np.ndarray]:
    mine = ctx.tasks == task
    return np.flatnonzero(mine), np.flatnonzero(~mine)


def share_none(ctx: Context, task: int) -> TaskPlan:
    """No sharing: the task's own rows only."""
    own, _ = _own_and_others(ctx, task)
    empty = np.zeros(0, dtype=np.int64)
    return _plan(ctx, own, empty, np.zeros(0, np.float32), np.zeros(0, bool))


def share_all(ctx: Context, task: int) -> TaskPlan:
    """Sharing all with true rewards (an oracle: needs every row's reward for every task)."""
    if ctx.oracle is None:
        raise SourceError("policy 'all' needs oracle rewards, and the source has none")
    own, others = _own_and_others(ctx, task)
    rewards = ctx.oracle[others, task]
    terminals = rewards > 0 if ctx.success_terminates else ctx.terminals[others]
    return _plan(ctx, own, others, rewards, terminals)


def share_uds(ctx: Context, task: int) -> TaskPlan:
    """Unlabeled data sharing: every other task's row with the task's minimum reward.

    With success-terminated rewards a minimum-reward row solves nothing, so it is not terminal;
    otherwise the environment's own terminals are kept.
    """
    own, others = _own_and_others(ctx, task)
    rewards = np.full(len(others), ctx.reward_min[task], dtype=np.float32)
    terminals = np.zeros(len(others), bool) if ctx.success_terminates else ctx.terminals[others]
    return _plan(ctx, own, others, rewards, terminals)


# Round 0 of the critic-weighted policies is their unweighted base; later rounds only reweight.
POLICIES: dict[str, Callable[[Context, int], TaskPlan]] = {
    "none": share_none,
    "all": share_all,
    "uds": share_uds,
    "cds": share_all,
    "cuds": share_uds,
}


def plan_task(kind: str, ctx: Context, task: int) -> TaskPlan:
    """The plan of one task under the policy ``kind``."""
    return POLICIES[kind](ctx, task)
