"""Vectorised labelling against plain references: the goal oracle, the Arrow arrays of a batch,
the non-finite check."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from relabel.rewards import goal_oracle
from relabel.sources.base import _bad_rows
from relabel.table import arrow_array

GOALS = np.array([[2.5, 2.5], [-2.5, -2.5], [2.5, -2.5]], np.float32)


def oracle_reference(positions, goals, radius):
    """One row and one goal at a time, as the oracle is defined (float32, as the data)."""
    out = np.zeros((len(positions), len(goals)), np.float32)
    for r, p in enumerate(positions):
        for i, g in enumerate(goals):
            out[r, i] = np.linalg.norm(p - g) <= radius
    return out


@pytest.mark.parametrize("radius", [0.5, 0.45, 1 / 3])
def test_goal_oracle_equals_the_row_by_row_reference(radius):
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, 300)
    on_circle = GOALS[1] + np.float32(radius) * np.c_[np.cos(angles), np.sin(angles)]  # the float32 edge
    positions = np.r_[rng.normal(scale=3, size=(300, 2)), on_circle, GOALS].astype(np.float32)
    got = goal_oracle(positions, GOALS, radius)
    assert got.dtype == np.float32 and got.shape == (len(positions), 3)
    assert np.array_equal(got, oracle_reference(positions, GOALS, radius))
    assert 0 < got[300:600, 1].sum() < 300  # the edge cases fall on both sides


@pytest.mark.parametrize("values", [
    np.linspace(-1, 1, 1001, dtype=np.float32), np.arange(17, dtype=np.int16), np.arange(9, dtype=np.int32),
    np.arange(10**4, dtype=np.int64)[::3], np.random.default_rng(1).random(1003) < 0.4,
    (np.random.default_rng(2).random(77) < 0.5)[5:], np.zeros(0, bool), np.zeros(0, np.float32),
], ids=lambda v: f"{v.dtype}-{len(v)}")
def test_arrow_array_is_pa_array(values):
    got = arrow_array(values)
    got.validate(full=True)
    assert got.type == pa.array(values).type and got.equals(pa.array(values)) and got.null_count == 0


def test_bad_rows_finds_every_nan_and_inf():
    values = np.ones((50, 3), np.float32)
    assert not _bad_rows(values).any()
    values[[3, 7, 41], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    assert np.array_equal(np.flatnonzero(_bad_rows(values)), [3, 7, 41])
    huge = np.full((4, 2), np.finfo(np.float64).max)  # a sum that overflows: still no bad row
    assert not _bad_rows(huge).any()
