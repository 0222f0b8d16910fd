"""The LeRobot v3 export, read back with pyarrow alone and checked against the build's Parquet."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from relabel import api
from relabel.cli import app
from relabel.errors import OutputError
from relabel.export import export_build
from relabel.rounds import read_round_weights
from relabel.table import to_matrix
from relabel.views import ExportWeights
from relabel.writers import lerobot as lerobot_writer
from tests.relabel.conftest import point_spec, write_point_minari


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """A uds + cuds build, cuds rescored twice from Q-values files (rounds 1 and 2)."""
    tmp_path = tmp_path_factory.mktemp("lerobot")
    source = {"kind": "minari", "path": str(write_point_minari(tmp_path / "src-root", "point-random-v0"))}
    spec = point_spec(tmp_path, source, sharing=[{"kind": "uds"}, {"kind": "cuds", "percentile": 50}],
                      output={"dir": str(tmp_path / "out"), "formats": ["parquet"]})
    manifest = api.build_file(spec)
    out = tmp_path / "out"
    rng = np.random.default_rng(0)
    for k in (1, 2):
        files = manifest["policies"]["cuds"]["files"]["parquet"]
        q = {name: rng.normal(size=pq.ParquetFile(out / rel).metadata.num_rows) for name, rel in files.items()}
        np.savez(tmp_path / f"q{k}.npz", **q)
        api.rescore(out, "cuds", q_values=tmp_path / f"q{k}.npz")
    return out, manifest


def read_dataset(root) -> dict:
    """What a reader without lerobot sees: meta/ JSON and Parquet, the frames in index order."""
    info = json.loads((root / "meta" / "info.json").read_text())
    frames = pq.read_table(sorted((root / "data").glob("*/*.parquet"))).sort_by("index")
    episodes = pq.read_table(sorted((root / "meta" / "episodes").glob("*/*.parquet"))).sort_by("episode_index")
    return {"info": info, "frames": frames, "episodes": episodes,
            "tasks": pq.read_table(root / "meta" / "tasks.parquet"),
            "stats": json.loads((root / "meta" / "stats.json").read_text())}


def test_frames_are_the_builds_rows_with_lerobots_layout(build, tmp_path):
    out, manifest = build
    paths = export_build(out, "lerobot", tmp_path / "lr")
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["point-uds", "point-cuds"]
    for policy, path in zip(("uds", "cuds"), paths, strict=True):
        d = read_dataset(tmp_path / "lr" / path.rsplit("/", 1)[-1])
        info, frames, episodes = d["info"], d["frames"], d["episodes"]
        files = manifest["policies"][policy]["files"]["parquet"]
        rows = {name: pq.read_table(out / rel) for name, rel in files.items()}
        assert info["codebase_version"] == "v3.0"
        assert info["total_frames"] == frames.num_rows == sum(t.num_rows for t in rows.values())
        assert info["total_episodes"] == episodes.num_rows and info["total_tasks"] == len(files)
        assert np.array_equal(frames.column("index").to_numpy(), np.arange(frames.num_rows))
        assert set(info["features"]) == set(frames.column_names)
        assert d["tasks"].column("task").to_pylist() == list(files)
        assert json.loads(d["tasks"].schema.metadata[b"pandas"])["index_columns"] == ["task"]
        task_of = frames.column("task_index").to_numpy()
        for i, (name, t) in enumerate(rows.items()):
            mine = frames.filter(task_of == i)
            weights = read_round_weights(out, policy, name, 2 if policy == "cuds" else 0)
            for ours, theirs in (("observation.state", "obs"), ("action", "action"),
                                 ("next.observation.state", "next_obs")):
                assert np.array_equal(to_matrix(mine.column(ours)), to_matrix(t.column(theirs)))
            col = {n: t.column(n).to_numpy() for n in ("reward", "terminal", "timeout", "shared", "source_task", "row")}
            assert np.array_equal(mine.column("next.reward").to_numpy(), col["reward"])
            assert np.array_equal(mine.column("next.done").to_numpy(), col["terminal"])
            assert np.array_equal(mine.column("next.truncated").to_numpy(), col["timeout"] & ~col["terminal"])
            assert np.array_equal(mine.column("next.success").to_numpy(), col["reward"] == 1)
            assert np.array_equal(mine.column("weight").to_numpy(), weights)  # the latest round
            for n in ("shared", "source_task", "row"):
                assert np.array_equal(mine.column(n).to_numpy(), col[n])
        check_episodes(frames, episodes, list(files))
        assert d["stats"]["next.reward"]["count"] == [frames.num_rows]
        assert d["stats"]["next.reward"]["mean"] == pytest.approx([frames.column("next.reward").to_numpy().mean()])
        obs = to_matrix(frames.column("observation.state"))
        assert d["stats"]["observation.state"]["min"] == pytest.approx(obs.min(axis=0).tolist())
        assert d["stats"]["observation.state"]["std"] == pytest.approx(obs.std(axis=0).tolist(), rel=1e-4)


def check_episodes(frames, episodes, tasks: list[str]) -> None:
    """Episodes cover the frames in order, end exactly at terminal or timeout rows, and say the
    task and the file their frames are in."""
    done = frames.column("next.done").to_numpy() | frames.column("next.truncated").to_numpy()
    starts, ends = episodes.column("dataset_from_index").to_numpy(), episodes.column("dataset_to_index").to_numpy()
    assert starts[0] == 0 and np.array_equal(starts[1:], ends[:-1]) and ends[-1] == frames.num_rows
    assert np.array_equal(np.flatnonzero(done), ends - 1)  # an episode ends at every end row, only there
    lengths = episodes.column("length").to_numpy()
    assert np.array_equal(lengths, ends - starts)
    frame_index = frames.column("frame_index").to_numpy()
    assert np.array_equal(frame_index, np.concatenate([np.arange(n) for n in lengths]))
    assert np.array_equal(frames.column("episode_index").to_numpy(), np.repeat(np.arange(len(lengths)), lengths))
    task_names = [t[0] for t in episodes.column("tasks").to_pylist()]
    first_task = frames.column("task_index").to_numpy()[starts]
    assert task_names == [tasks[i] for i in first_task]
    assert set(episodes.column("data/file_index").to_pylist()) == {0}


def test_scores_sidecar_has_every_rounds_weights_by_episode_and_frame(build, tmp_path):
    out, manifest = build
    [path] = export_build(out, "lerobot", tmp_path / "lr", ["cuds"])
    root = tmp_path / "lr" / "point-cuds"
    scores = pq.read_table(root / "relabel_scores.parquet").sort_by("index")
    frames = pq.read_table(sorted((root / "data").glob("*/*.parquet"))).sort_by("index")
    assert scores.column_names == ["index", "episode_index", "frame_index", "task_index",
                                   "weight_round_0", "weight_round_1", "weight_round_2"]
    for key in ("index", "episode_index", "frame_index", "task_index"):
        assert np.array_equal(scores.column(key).to_numpy(), frames.column(key).to_numpy())
    task_of = scores.column("task_index").to_numpy()
    for i, name in enumerate(manifest["tasks"]):
        for k in (0, 1, 2):
            mine = scores.filter(task_of == i).column(f"weight_round_{k}").to_numpy()
            assert np.array_equal(mine, read_round_weights(out, "cuds", name, k))
    relabel = json.loads((root / "meta" / "relabel.json").read_text())
    assert relabel["relabel"]["round"] == "2" and list(relabel["tasks"]) == manifest["tasks"]
    assert not (tmp_path / "lr" / "point-uds").exists()


def test_round_zero_and_resampled_exports(build, tmp_path):
    out, _ = build
    export_build(out, "lerobot", tmp_path / "r0", ["cuds"], weights=ExportWeights(round=0))
    r0 = read_dataset(tmp_path / "r0" / "point-cuds")
    assert r0["frames"].column("weight").to_numpy().tolist() == pytest.approx(
        np.concatenate([read_round_weights(out, "cuds", n, 0) for n in ("g0", "g1", "g2")]).tolist())
    export_build(out, "lerobot", tmp_path / "rs", ["cuds"], weights=ExportWeights("resample", copies=2))
    rs = read_dataset(tmp_path / "rs" / "point-cuds")
    check_episodes(rs["frames"], rs["episodes"], ["g0", "g1", "g2"])
    assert not (tmp_path / "rs" / "point-cuds" / "relabel_scores.parquet").exists()  # frames are not rows


def test_an_interrupted_export_leaves_nothing_that_looks_complete(build, tmp_path, monkeypatch):
    out, _ = build
    export_build(out, "lerobot", tmp_path / "lr", ["uds"])
    before = read_dataset(tmp_path / "lr" / "point-uds")["info"]
    calls = []

    def interrupt(self, task_index, episode):
        calls.append(1)
        if len(calls) > 3:
            raise KeyboardInterrupt
        return original(self, task_index, episode)

    original = lerobot_writer.LeRobotWriter.add_episode
    monkeypatch.setattr(lerobot_writer.LeRobotWriter, "add_episode", interrupt)
    with pytest.raises(KeyboardInterrupt):
        export_build(out, "lerobot", tmp_path / "lr", ["uds"])
    assert [p.name for p in (tmp_path / "lr").iterdir()] == ["point-uds"]  # no temp folder left
    assert read_dataset(tmp_path / "lr" / "point-uds")["info"] == before  # the previous export stands


def test_cli_export_lerobot_prints_the_folder_and_refuses_a_bad_fps(build, tmp_path):
    out, _ = build
    runner = CliRunner()
    result = runner.invoke(app, ["export", str(out), "--format", "lerobot", "--policy", "uds", "--dest",
                                 str(tmp_path / "lr"), "--fps", "20", "-q"])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(tmp_path / "lr" / "point-uds")
    assert json.loads((tmp_path / "lr" / "point-uds" / "meta" / "info.json").read_text())["fps"] == 20
    bad = runner.invoke(app, ["export", str(out), "--format", "lerobot", "--fps", "0"])
    assert bad.exit_code == 2 and "--fps 0: expected an integer >= 1" in bad.output
    with pytest.raises(OutputError, match="--fps"):
        export_build(out, "lerobot", fps=0)
