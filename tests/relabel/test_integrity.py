"""Nothing goes silently wrong: non-finite sources and critics, changed task files, rounds of
another build, two writers on one folder."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from relabel import api
from relabel.errors import OutputError, SourceError
from relabel.manifest import build_lock, verify_build_files
from relabel.rounds import commit_round, read_round_weights
from tests.relabel.cli_checks import assert_one_line_error, flat_arrays, flat_spec, run, write_h5


def _nan_source(tmp_path, column="observations", rows=(7, 33)):
    arrays = flat_arrays()
    arrays[column] = arrays[column].copy()
    for r in rows:
        arrays[column][r] = np.nan if r % 2 else np.inf
    return write_h5(tmp_path / "nan.hdf5", **arrays)


@pytest.mark.parametrize("column", ["observations", "actions", "rewards"])
def test_non_finite_source_is_refused_naming_column_and_row(tmp_path, column):
    spec = flat_spec(tmp_path, _nan_source(tmp_path, column))
    line = assert_one_line_error(run("build", spec, "-q"), f"{column}: 2 rows hold NaN or inf, the first is row 7")
    assert "nonfinite: drop" in line
    assert not (tmp_path / "out").exists()


def test_nonfinite_drop_leaves_the_rows_out_and_cuts_the_segment(tmp_path):
    spec = flat_spec(tmp_path, _nan_source(tmp_path, rows=(7, 33)), nonfinite="drop")
    manifest = api.build_file(spec)
    prep = api.prepare(api.load_spec(spec))
    cols = prep.data.columns
    # 60 rows, 3 timeout rows dropped (no next_observations), and rows 6, 7 (next_obs of 6 is obs
    # of 7) and 32, 33.
    assert prep.data.n_rows == 60 - 3 - 4
    assert np.isfinite(cols.obs).all() and np.isfinite(cols.next_obs).all()
    assert cols.timeouts[np.flatnonzero((cols.episodes == 0) & (cols.steps == 5))].all()
    for name in manifest["tasks"]:
        t = pq.read_table(tmp_path / "out" / "uds" / f"{name}.parquet")
        obs = t.column("obs").combine_chunks().flatten().to_numpy()
        assert np.isfinite(obs).all()
    assert sum(s["rows_own"] for s in manifest["policies"]["none"]["tasks"].values()) == prep.data.n_rows


class _NanCritic(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        q = obs[:, 0] + action[:, 0]
        return torch.where(obs[:, 1] > 1.0, torch.full_like(q, float("nan")), q)


def _save(module, folder):
    folder.mkdir()
    torch.jit.script(module).save(str(folder / "critic.pt"))
    (folder / "critic.json").write_text(json.dumps(
        {"format_version": 1, "obs_dim": 3, "act_dim": 2, "tasks": ["a", "b"]}))
    return folder


@pytest.fixture
def flat_build(tmp_path):
    spec = flat_spec(tmp_path, write_h5(tmp_path / "src.hdf5", **flat_arrays()))
    api.build_file(spec)
    return tmp_path / "out"


def test_nan_critic_writes_no_round(flat_build, tmp_path):
    critic = _save(_NanCritic(), tmp_path / "critic")
    assert_one_line_error(run("rescore", flat_build, "--policy", "cuds", "--critic", critic, "-q"),
                          "Q-values for task 'a' are NaN or inf")
    assert not list((flat_build / "cuds" / "rounds").glob("*"))
    assert api.read_manifest(flat_build)["policies"]["cuds"]["rounds"] == []


def _flip_a_bit(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def _swap(out):
    a, b = out / "uds" / "a.parquet", out / "uds" / "b.parquet"
    tmp = a.with_name("x")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def _rows_reversed(out):
    path = out / "uds" / "a.parquet"
    t = pq.read_table(path)
    pq.write_table(t.take(np.arange(len(t))[::-1]), path, compression="zstd")


def _rows_dropped(out):
    path = out / "uds" / "a.parquet"
    pq.write_table(pq.read_table(path).slice(1), path)


@pytest.mark.parametrize("damage", [
    lambda out: _flip_a_bit(out / "uds" / "a.parquet"), _swap, _rows_reversed, _rows_dropped,
])
def test_changed_task_file_is_refused_by_export_and_train(flat_build, damage):
    from train.data import DataError, load_dataset

    damage(flat_build)
    assert_one_line_error(run("export", flat_build, "--format", "hdf5", "--policy", "uds"), "uds/")
    with pytest.raises(DataError, match="uds/"):
        load_dataset(flat_build, "uds")
    load_dataset(flat_build, "none")  # the files of other policies are still good


def test_inspect_notices_a_missing_file(flat_build):
    (flat_build / "cuds" / "b.parquet").unlink()
    result = run("inspect", flat_build)
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    assert "cuds/b.parquet: missing" in result.output.strip().splitlines()[-1]


def test_rounds_of_another_build_are_refused(tmp_path, flat_build):
    from train.data import DataError, load_dataset

    run_rounds = tmp_path / "run" / "rounds"
    api.rescore(flat_build, "cuds", _save(_Linear(), tmp_path / "critic"))
    api.rescore(flat_build, "cuds", tmp_path / "critic", rounds_dir=run_rounds)
    old_round = tmp_path / "old-round"
    shutil.copytree(flat_build / "cuds" / "rounds" / "1", old_round)
    old_records = api.read_rounds(flat_build, "cuds")
    assert load_dataset(flat_build, "cuds").round == 1
    # Rebuild the same folder with another split: rows come in another order.
    api.build_file(flat_spec(tmp_path, tmp_path / "src.hdf5",
                             split={"kind": "random_chunks", "n_chunks": 6, "seed": 5}))
    assert not (flat_build / "cuds" / "rounds").exists()
    assert load_dataset(flat_build, "cuds").round == 0
    shutil.copytree(old_round, flat_build / "cuds" / "rounds" / "1")
    assert load_dataset(flat_build, "cuds").round == 0  # a folder without a record is no round
    with pytest.raises(OutputError, match="no weights round 1"):
        read_round_weights(flat_build, "cuds", "a", 1)
    manifest = json.loads((flat_build / "manifest.json").read_text())
    manifest["policies"]["cuds"]["rounds"] = old_records  # and its record copied in too
    (flat_build / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="round 1 was made for another build"):
        load_dataset(flat_build, "cuds")
    with pytest.raises(OutputError, match="round 1 was made for another build"):
        read_round_weights(flat_build, "cuds", "a", 1)
    with pytest.raises(OutputError, match="made for another build"):
        api.read_rounds(flat_build, "cuds", run_rounds)
    with pytest.raises(DataError, match="made for another build"):
        load_dataset(flat_build, "cuds", rounds_root=run_rounds)


class _Linear(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return obs.sum(1) - action.sum(1) + task.float()


def test_second_writer_on_a_folder_fails_clearly(flat_build, tmp_path):
    before = (flat_build / "manifest.json").read_bytes()
    with build_lock(flat_build):
        assert_one_line_error(run("build", tmp_path / "flat.yaml", "-q"), "another relabel process")
        assert_one_line_error(run("rescore", flat_build, "--policy", "cuds", "--critic",
                                  _save(_Linear(), tmp_path / "critic"), "-q"), "another relabel process")
    assert (flat_build / "manifest.json").read_bytes() == before
    verify_build_files(flat_build, "uds")
    assert run("build", tmp_path / "flat.yaml", "-q").exit_code == 0  # the lock is gone with its holder


def test_source_error_names_the_nan_row_in_the_library_too(tmp_path):
    with pytest.raises(SourceError, match="rewards: 1 rows hold NaN or inf, the first is row 12"):
        api.build_file(flat_spec(tmp_path, _nan_source(tmp_path, "rewards", rows=(12,))))


class _FiniteCritic(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return obs[:, 0] + action[:, 0]


@pytest.mark.parametrize("value", [float("nan"), 5.0, -1.0])
def test_round_weights_outside_zero_one_are_refused(flat_build, tmp_path, value):
    import pyarrow as pa

    from relabel.errors import OutputError

    critic = _save(_FiniteCritic(), tmp_path / "critic")
    assert run("rescore", flat_build, "--policy", "cuds", "--critic", critic, "-q").exit_code == 0
    path = flat_build / "cuds" / "rounds" / "1" / "a.parquet"
    good = read_round_weights(flat_build, "cuds", "a", 1)
    assert np.isfinite(good).all() and ((good >= 0) & (good <= 1)).all()
    table = pq.read_table(path)
    weights = table.column("weight").to_numpy().copy()
    weights[3] = value
    pq.write_table(table.set_column(table.schema.get_field_index("weight"), "weight", pa.array(weights)), path)
    with pytest.raises(OutputError, match="a.parquet: .*the file was changed|sha256 mismatch"):
        read_round_weights(flat_build, "cuds", "a", 1)
    # Recorded as written (a writer that got the weights wrong): the values are checked too.
    manifest = api.read_manifest(flat_build)
    commit_round(flat_build, manifest, "cuds", api.read_rounds(flat_build, "cuds")[0])
    with pytest.raises(OutputError, match=r"weight: 1 values outside \[0, 1\] or not finite .* at row 3"):
        read_round_weights(flat_build, "cuds", "a", 1)
