"""Exports as other code reads them: D4RL-style loaders, Minari's env recovery, pandas/polars.

Each test here backs one worked example of docs/INTEROP.md.
"""

from __future__ import annotations

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from relabel import api
from relabel.eval_env import evaluation_env
from relabel.export import export_build
from relabel.views import ExportWeights
from tests.relabel.conftest import point_spec, write_point_minari

D4RL_ROOT_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


def qlearning_dataset(dataset: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """D4RL's ``qlearning_dataset`` rule with ``terminate_on_end=False``, vectorized: transition i
    is (observations[i], observations[i + 1]) for i < N - 1, and rows with a timeout are dropped
    (their successor starts another segment)."""
    n = len(dataset["rewards"])
    keep = ~dataset["timeouts"][: n - 1].astype(bool)
    return {
        "observations": dataset["observations"][: n - 1][keep],
        "actions": dataset["actions"][: n - 1][keep],
        "next_observations": dataset["observations"][1:][keep],
        "rewards": dataset["rewards"][: n - 1][keep],
        "terminals": dataset["terminals"][: n - 1][keep].astype(bool),
        "index": np.flatnonzero(keep),
    }


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """A uds + cuds build whose spec names a PointMaze evaluation env."""
    tmp_path = tmp_path_factory.mktemp("interop")
    source = {"kind": "minari", "path": str(write_point_minari(tmp_path / "src-root", "point-random-v0"))}
    spec = point_spec(
        tmp_path, source,
        sharing=[{"kind": "uds"}, {"kind": "cuds", "percentile": 50}],
        output={"dir": str(tmp_path / "out"), "formats": ["parquet"]},
        evaluation={"kind": "maze", "env_id": "PointMaze_UMaze-v3", "max_episode_steps": 120},
    )
    return tmp_path / "out", api.build_file(spec)


def load_d4rl(path) -> dict[str, np.ndarray]:
    with h5py.File(path) as f:
        return {k: f[k][:] for k in D4RL_ROOT_KEYS} | {"infos/row": f["infos/row"][:]}


@pytest.mark.parametrize("weights", ["column", "resample"])
def test_d4rl_file_passes_the_qlearning_loader(build, tmp_path, weights):
    out, manifest = build
    paths = export_build(out, "d4rl", tmp_path / "d4rl", ["uds"], weights=ExportWeights(weights, copies=2))
    assert paths == [str(tmp_path / "d4rl" / "uds" / f"{n}.hdf5") for n in manifest["tasks"]]
    for name, path in zip(manifest["tasks"], paths, strict=True):
        d = load_d4rl(path)
        n = len(d["rewards"])
        assert d["observations"].shape == d["next_observations"].shape == (n, manifest["obs_dim"])
        assert d["actions"].shape == (n, manifest["act_dim"]) and d["terminals"].dtype == bool
        ends = d["terminals"] | d["timeouts"]
        assert ends[-1]
        inner = np.flatnonzero(~ends)
        assert np.array_equal(d["next_observations"][inner], d["observations"][inner + 1])
        q = qlearning_dataset(d)
        assert len(q["rewards"]) == n - 1 - int(d["timeouts"][:-1].sum())
        live = ~q["terminals"]  # D4RL's next observation is only used where the row is not terminal
        assert np.array_equal(q["next_observations"][live], d["next_observations"][q["index"][live]])
        build_rows = pq.read_table(out / "uds" / f"{name}.parquet", columns=["row"]).column(0).to_numpy()
        if weights == "column":
            assert np.array_equal(d["infos/row"], build_rows)
        else:
            assert np.array_equal(np.unique(d["infos/row"]), np.unique(build_rows))  # uds: all weights 1
            assert n == 2 * len(build_rows)


def test_minari_export_recovers_the_evaluation_env(build, tmp_path):
    import minari

    out, manifest = build
    export_build(out, "minari", tmp_path / "root", ["uds"])
    name = manifest["tasks"][0]
    ds = minari.MinariDataset(tmp_path / "root" / f"point-uds-{name}-v0" / "data")
    for eval_env in (False, True):
        env = ds.recover_environment(eval_env=eval_env)
        assert env.spec.id == "PointMaze_UMaze-v3" and env.spec.max_episode_steps == 120
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
        env.close()
    assert "evaluation env PointMaze_UMaze-v3" in ds.storage.metadata["description"]


def test_minari_files_of_a_build_carry_the_env_too(tmp_path, point_source):
    import minari

    spec = point_spec(tmp_path, point_source, sharing=[{"kind": "uds"}],
                      output={"dir": str(tmp_path / "out"), "formats": ["parquet", "minari"]},
                      evaluation={"kind": "maze", "env_id": "PointMaze_UMaze-v3", "max_episode_steps": 90})
    manifest = api.build_file(spec)
    for path in manifest["policies"]["uds"]["files"]["minari"].values():
        ds = minari.MinariDataset(f"{path}/data")
        assert ds.recover_environment(eval_env=True).spec.max_episode_steps == 90


def test_metaworld_env_specs_by_registered_id_or_by_name():
    spec = {"evaluation": {"kind": "metaworld", "max_episode_steps": 150, "envs": {
        "a": "relabel.sources.generate.metaworld:relabel/MetaWorld-door-open-v3", "b": "door-close-v3"}}}
    by_id = evaluation_env(spec, "a")
    assert by_id.spec.id == "relabel/MetaWorld-door-open-v3" and by_id.spec.max_episode_steps == 150
    assert isinstance(by_id.spec.entry_point, str)  # so the spec survives Minari's JSON
    assert by_id.spec.to_json()
    by_name = evaluation_env(spec, "b")
    assert by_name.spec is None and "door-close-v3" in by_name.note
    assert evaluation_env({}, "a").spec is None


def test_pandas_and_polars_read_the_parquet_files(build):
    """The INTEROP example: shared rows and their weights per task, with either library."""
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    out, manifest = build
    name = manifest["tasks"][0]
    path = out / "uds" / f"{name}.parquet"
    frame = pd.read_parquet(path)
    lazy = pl.scan_parquet(path).group_by("shared").agg(pl.len().alias("rows"), pl.col("weight").mean())
    by_shared = {row["shared"]: row["rows"] for row in lazy.collect().to_dicts()}
    stats = manifest["policies"]["uds"]["tasks"][name]
    assert by_shared == {False: stats["rows_own"], True: stats["rows_shared"]}
    assert int((~frame["shared"]).sum()) == stats["rows_own"]
    assert np.stack(frame["obs"].to_numpy()).shape == (len(frame), manifest["obs_dim"])
    assert pl.read_parquet(path)["obs"].dtype == pl.Array(pl.Float32, manifest["obs_dim"])


@pytest.mark.parametrize("storage", ["arrow", "parquet"])
def test_minari_arrow_and_parquet_exports_hold_the_hdf5_exports_episodes(build, tmp_path, monkeypatch, storage):
    import minari

    out, manifest = build
    export_build(out, "minari", tmp_path / "h5", ["uds"])
    export_build(out, "minari", None, ["uds"], minari_format=storage)  # default root OUT/minari-<storage>
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / f"minari-{storage}"))
    for name in manifest["tasks"]:
        dataset_id = f"point-uds-{name}-v0"
        ref = minari.MinariDataset(tmp_path / "h5" / dataset_id / "data")
        got = minari.load_dataset(dataset_id)  # Minari's own loader, from its root
        assert got.storage.metadata["data_format"] == storage
        assert got.total_steps == ref.total_steps and got.total_episodes == ref.total_episodes
        for a, b in zip(ref.iterate_episodes(), got.iterate_episodes(), strict=True):
            np.testing.assert_array_equal(a.observations, b.observations)
            np.testing.assert_array_equal(a.actions, b.actions)
            np.testing.assert_array_equal(a.rewards, b.rewards)
            np.testing.assert_array_equal(a.infos["weight"], b.infos["weight"][1:])  # the reset's first
            assert b.infos["weight"][0] == b.infos["weight"][1]
        assert got.recover_environment().spec.id == "PointMaze_UMaze-v3"


def test_unknown_minari_storage_is_one_line(build):
    from relabel.errors import OutputError

    with pytest.raises(OutputError, match="--minari-format 'zarr': expected one of hdf5, arrow, parquet"):
        export_build(build[0], "minari", None, ["uds"], minari_format="zarr")
