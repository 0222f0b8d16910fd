"""Reading effective datasets, weight rounds, and the stratified sampler's proportions."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from train.data import (
    DataError,
    StratifiedSampler,
    apply_round,
    latest_round,
    load_dataset,
    read_manifest,
)


def row_keys(dataset) -> dict[tuple[int, bytes], bool]:
    """(task, obs bytes) -> shared, for every stored row (obs are random: unique in a task)."""
    keys = {}
    for t, rows in enumerate(dataset.rows):
        for i in range(len(rows.rewards)):
            keys[t, rows.obs[i].tobytes()] = i >= rows.n_own
    return keys


def test_load_dataset_counts_and_order(fake_out, dims):
    OBS_DIM, ACT_DIM = dims
    manifest = read_manifest(fake_out)
    for policy in ("none", "uds"):
        ds = load_dataset(fake_out, policy)
        assert (ds.obs_dim, ds.act_dim) == (OBS_DIM, ACT_DIM)
        for task, rows in zip(ds.tasks, ds.rows, strict=True):
            stats = manifest["policies"][policy]["tasks"][task]
            assert (rows.n_own, rows.n_shared) == (stats["rows_own"], stats["rows_shared"])
            assert rows.obs.shape == (rows.n_own + rows.n_shared, OBS_DIM)
            assert rows.actions.dtype == np.float32
            table = pq.read_table(fake_out / policy / f"{task}.parquet")
            shared = table.column("shared").to_numpy()
            assert not shared[rows.order[: rows.n_own]].any()
            assert shared[rows.order[rows.n_own :]].all()
        if policy == "none":
            assert all(r.n_shared == 0 for r in ds.rows)


@pytest.mark.parametrize("policy", ["none", "uds"])
def test_sampler_draws_documented_proportions(fake_out, policy, dims):
    OBS_DIM = dims[0]
    ds = load_dataset(fake_out, policy)
    keys = row_keys(ds)
    sampler = StratifiedSampler(ds, batch_per_task=16, shared_fraction=0.25, seed=0)
    batch = sampler.sample()
    assert batch.obs.shape == (3 * 16, OBS_DIM)
    for j in range(3 * 16):
        assert batch.task[j].item() == j // 16
        shared = keys[j // 16, batch.obs[j].numpy().tobytes()]  # KeyError: row of another task
        expect_shared = policy == "uds" and j % 16 < 4  # round(0.25 * 16) shared slots first
        assert shared == expect_shared


def test_sampler_is_uniform_with_replacement(fake_out):
    ds = load_dataset(fake_out, "uds")
    keys = row_keys(ds)
    sampler = StratifiedSampler(ds, batch_per_task=20, seed=1)
    counts = np.zeros(ds.rows[2].n_own)
    index = {ds.rows[2].obs[i].tobytes(): i for i in range(ds.rows[2].n_own)}
    for _ in range(300):
        batch = sampler.sample()
        for j in range(50, 60):  # task 2: slots 40-49 shared, 50-59 own
            counts[index[batch.obs[j].numpy().tobytes()]] += 1
            assert keys[2, batch.obs[j].numpy().tobytes()] is False
    expected = counts.sum() / len(counts)
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < len(counts) + 5 * np.sqrt(2 * len(counts))  # loose chi-square bound


def test_task_without_shared_rows_takes_all_own(fake_out):
    ds = load_dataset(fake_out, "uds")
    ds.rows[1].n_own += ds.rows[1].n_shared  # pretend task 1 has no shared rows
    ds.rows[1].n_shared = 0
    sampler = StratifiedSampler(ds, batch_per_task=10, seed=0)
    assert sampler.k_shared.tolist() == [5, 0, 5]


def test_sampler_rewards_scaled_and_weights(fake_out, make_round):
    make_round(fake_out, "uds", 1, seed=3)
    ds = load_dataset(fake_out, "uds")
    assert ds.round == 1
    keys = {}
    for t, rows in enumerate(ds.rows):
        for i in range(len(rows.rewards)):
            keys[t, rows.obs[i].tobytes()] = (rows.rewards[i], rows.weights[i], i >= rows.n_own)
    for prob in (0.0, 1.0):
        sampler = StratifiedSampler(ds, 16, weight_own_prob=prob, reward_scale=10.0, reward_bias=-5.0, seed=2)
        batch = sampler.sample()
        for j in range(len(batch.reward)):
            reward, weight, shared = keys[j // 16, batch.obs[j].numpy().tobytes()]
            assert batch.reward[j].item() == pytest.approx(10 * reward - 5)
            want = weight if shared or prob == 1.0 else 1.0
            assert batch.weight[j].item() == pytest.approx(want)
    half = StratifiedSampler(ds, 200, weight_own_prob=0.5, seed=0).sample()
    own_weighted = [
        half.weight[j].item() != 1.0
        for j in range(600)
        if not keys[j // 200, half.obs[j].numpy().tobytes()][2]
    ]
    assert 0.4 < np.mean(own_weighted) < 0.6


def test_rounds_latest_and_explicit(fake_out, make_round):
    assert latest_round(fake_out, "uds") == 0
    w1 = make_round(fake_out, "uds", 1, seed=1)
    w2 = make_round(fake_out, "uds", 2, seed=2)
    (fake_out / "uds" / "rounds" / "3").mkdir()  # a folder without a record: ignored
    ds = load_dataset(fake_out, "uds")
    assert ds.round == 2
    for rows, weights in zip(ds.rows, w2, strict=True):
        np.testing.assert_array_equal(rows.weights, weights[rows.order])
    apply_round(ds, 1)
    np.testing.assert_array_equal(ds.rows[0].weights, w1[0][ds.rows[0].order])
    apply_round(ds, 0)
    assert (ds.rows[0].weights == 1.0).all()
    assert load_dataset(fake_out, "uds", round=0).round == 0


def test_sampler_is_seeded_and_restorable(fake_out):
    ds = load_dataset(fake_out, "uds")
    a, b = StratifiedSampler(ds, 8, seed=5), StratifiedSampler(ds, 8, seed=5)
    torch.testing.assert_close(a.sample().obs, b.sample().obs)
    state = a.state()
    first = a.sample().obs
    a.load_state(state)
    torch.testing.assert_close(a.sample().obs, first)
    assert not torch.equal(StratifiedSampler(ds, 8, seed=6).sample().obs, b.sample().obs)


def test_missing_manifest_policy_and_files(fake_out, tmp_path):
    with pytest.raises(DataError, match="manifest.json: not found"):
        load_dataset(tmp_path / "nothing", "uds")
    with pytest.raises(DataError, match="no policy 'cuds' \\(has: none, uds\\)"):
        load_dataset(fake_out, "cuds")
    (fake_out / "uds" / "bottom.parquet").unlink()
    with pytest.raises(DataError, match="bottom.parquet: missing"):
        load_dataset(fake_out, "uds")
    manifest = json.loads((fake_out / "manifest.json").read_text())
    manifest["format_version"] = 99
    (fake_out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="format_version 99"):
        load_dataset(fake_out, "none")


def test_round_with_wrong_length_is_refused(fake_out, make_round):
    make_round(fake_out, "uds", 1, rows=3)
    with pytest.raises(DataError, match="round 1 has 3 rows, uds/far-corner.parquet has 130"):
        load_dataset(fake_out, "uds")


def test_own_weight_probability_comes_from_the_spec_unless_configured():
    from train.data import own_weight_probability

    manifest = {"spec": {"sharing": [{"kind": "uds"}, {"kind": "cuds", "weight_own_prob": 0.5}]}}
    assert own_weight_probability(None, manifest, "cuds") == 0.5
    assert own_weight_probability(None, manifest, "uds") == 0.0
    assert own_weight_probability(0.25, manifest, "cuds") == 0.25
    assert own_weight_probability(None, {}, "cuds") == 0.0
