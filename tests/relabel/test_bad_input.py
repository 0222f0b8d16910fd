"""Bad input of every class the CLI meets: one line `WHERE: what`, exit 2, never a traceback."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from tests.relabel.cli_checks import assert_one_line_error, flat_arrays, flat_spec, run, write_h5

SPEC = Path(__file__).parents[2] / "specs" / "pointmaze_medium.yaml"


def _spec_text(**changes) -> str:
    data = yaml.safe_load(SPEC.read_text())
    for path, value in changes.items():
        node = data
        *parents, last = path.split("__")
        for p in parents:
            node = node[int(p)] if p.isdigit() else node[p]
        node[int(last) if last.isdigit() else last] = value
    return yaml.safe_dump(data)


@pytest.mark.parametrize(("content", "match"), [
    (b"name: caf\xe9\n", "not UTF-8 text (byte 0xe9 at offset 9)"),
    (("tasks: " + "[" * 500 + "]" * 500 + "\n").encode(), "nested too deeply"),
    (_spec_text(split__seed=-1).encode(), "split.seed: should be greater than or equal to 0"),
    (_spec_text(split__n_chunks=10**30).encode(), "split.n_chunks: should be less than or equal to"),
    (_spec_text(tasks__0__goal=[float("nan"), 1.0]).encode(), "tasks[0].goal[0]: should be a finite number"),
    (_spec_text(reward__radius=float("inf")).encode(), "reward.radius: should be a finite number"),
    (_spec_text(sharing__3__tau_floor=float("inf")).encode(), "sharing[3].tau_floor: should be a finite number"),
    (_spec_text(source__params__noise=float("nan")).encode(), "source.params: noise: should be a finite number"),
    (_spec_text(source__params__transitions=10**12).encode(), "transitions 1000000000000 is over the limit"),
    (_spec_text(source__params__transitions=10**30).encode(), "is over the limit of"),
    (b"name: a\nname: b\n", "invalid YAML: line 2: key 'name' given twice"),
    (_spec_text().replace("name: pointmaze", "name: x\nname: pointmaze", 1).encode(), "key 'name' given twice"),
    (_spec_text(reward__radius=0.5).replace("radius: 0.5", "radius: 0.5\n  radius: 0.7").encode(),
     "key 'radius' given twice"),
    (_spec_text(observation=["observation", "achieved_goal", "observation"]).encode(),
     "observation: key 'observation' listed twice"),
    (_spec_text(tasks__0__goal=[1e12, 1.0]).encode(), "tasks[0].goal: (1e+12, 1) is outside the maze: the PointMaze "
                                                     "medium maze spans x in [-4, 4], y in [-4, 4]"),
    (_spec_text(tasks__1__goal=[0.0, -1e30]).encode(), "tasks[1].goal: (0, -1e+30) is outside the maze"),
    (_spec_text(tasks__2__goal=[4.5, 0.0]).encode(), "tasks[2].goal: (4.5, 0) is outside the maze"),
    (_spec_text(source__params__noise=1.8e19).encode(), "noise 1.8e+19 is over the limit of 10"),
])
def test_bad_spec_files(tmp_path, content, match):
    path = tmp_path / "bad.yaml"
    path.write_bytes(content)
    assert_one_line_error(run("build", path, "--dry-run"), match)


def test_absurd_size_is_refused_before_anything_is_allocated(tmp_path):
    import resource

    path = tmp_path / "big.yaml"
    path.write_text(_spec_text(source__params__transitions=10**12))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    line = assert_one_line_error(run("build", path, "--quiet"), "GB of memory")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB
    assert "20000000" in line


def test_dry_run_neither_generates_nor_caches(tmp_path):
    result = run("build", SPEC, "--dry-run")
    assert result.exit_code == 0, result.output
    assert "not generated yet" in result.output
    assert not (tmp_path / "cache").exists()  # RELABEL_CACHE of this test (conftest)


@pytest.mark.parametrize(("change", "match"), [
    ({"actions": np.zeros((59, 2), np.float32)}, "actions has 59 rows, observations has 60"),
    ({k: np.zeros((0,) + v.shape[1:], v.dtype) for k, v in flat_arrays().items()}, "no transitions"),
    ({"rewards": np.zeros((60, 2), np.float32)}, "rewards: expected one value per row, got shape (60, 2)"),
    ({"observations": np.array([b"abc"] * 60)}, "observations: expected numbers, got dtype"),
    ({"next_observations": np.zeros((60, 4), np.float32)}, "next_observations has 4 values per row"),
])
def test_bad_hdf5_sources(tmp_path, change, match):
    src = write_h5(tmp_path / "src.hdf5", **{**flat_arrays(), **change})
    assert_one_line_error(run("build", flat_spec(tmp_path, src), "-q"), f"{src}: {match}")


def test_hdf5_source_that_is_a_folder(tmp_path):
    (tmp_path / "dir.hdf5").mkdir()
    assert_one_line_error(run("build", flat_spec(tmp_path, tmp_path / "dir.hdf5"), "-q"), "is a folder")


def _damage_minari(data: Path, how: str) -> None:
    import h5py

    main = data / "main_data.hdf5"
    if how == "no main file":
        main.unlink()
    elif how == "truncated":
        main.write_bytes(main.read_bytes()[:2000])
    elif how == "metadata invalid":
        (data / "metadata.json").write_text("{not json")
    elif how == "metadata empty":
        (data / "metadata.json").write_text("{}")
    else:
        with h5py.File(main, "a") as f:
            if how == "no episode":
                del f["episode_3"]
            elif how == "no actions":
                del f["episode_3/actions"]
            else:  # rewards shorter than actions
                r = f["episode_3/rewards"][:-1]
                del f["episode_3/rewards"]
                f["episode_3/rewards"] = r


@pytest.mark.parametrize("how", ["no main file", "truncated", "metadata invalid", "metadata empty",
                                 "no episode", "no actions", "short rewards"])
def test_damaged_minari_folders(tmp_path, point_source, how):
    from tests.relabel.conftest import point_spec

    data = Path(point_source["path"]) / "data"
    _damage_minari(data, how)
    assert_one_line_error(run("build", point_spec(tmp_path, point_source), "-q"), point_source["path"])


@pytest.fixture
def flat_build(tmp_path):
    src = write_h5(tmp_path / "src.hdf5", **flat_arrays())
    spec = flat_spec(tmp_path, src)
    result = run("build", spec, "-q")
    assert result.exit_code == 0, result.output
    return tmp_path / "out"


@pytest.mark.parametrize(("damage", "match"), [
    (lambda out: (out / "manifest.json").write_text("[1, 2]"), "expected a JSON object, got list"),
    (lambda out: _edit_manifest(out, lambda m: m.pop("policies")), "policies: missing"),
    (lambda out: _edit_manifest(out, lambda m: m.pop("spec")), "spec: missing"),
    (lambda out: _edit_manifest(out, lambda m: m.__setitem__("obs_dim", 7)), "manifest's obs_dim says 7"),
    (lambda out: (out / "uds" / "a.parquet").unlink(), "a.parquet: missing"),
    (lambda out: _truncate(out / "uds" / "a.parquet"), "the file was changed"),
])
def test_damaged_build_folders_on_export(flat_build, damage, match):
    damage(flat_build)
    assert_one_line_error(run("export", flat_build, "--format", "hdf5", "--dest", flat_build.parent / "x"),
                          match)


def _edit_manifest(out: Path, change) -> None:
    m = json.loads((out / "manifest.json").read_text())
    change(m)
    (out / "manifest.json").write_text(json.dumps(m))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-100])


class _TwoTasks(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.one_hot(task, 2).float().sum(1) + obs[:, :3].sum(1) + action[:, :2].sum(1)


class _WrongInput(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(9, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.layer(torch.cat([obs, action], 1)).squeeze(1)


class _Matrix(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], 3)


def _critic(folder: Path, module=None, meta=None, raw: bytes | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if raw is not None:
        (folder / "critic.pt").write_bytes(raw)
    else:
        torch.jit.script(module or _TwoTasks()).save(str(folder / "critic.pt"))
    body = meta if meta is not None else {"format_version": 1, "obs_dim": 3, "act_dim": 2, "tasks": ["a", "b"]}
    (folder / "critic.json").write_text(body if isinstance(body, str) else json.dumps(body))
    return folder


_META = {"format_version": 1, "obs_dim": 3, "act_dim": 2, "tasks": ["a", "b"]}


@pytest.mark.parametrize(("make", "match"), [
    (lambda d: _critic(d, raw=np.random.default_rng(0).bytes(300)), "not a TorchScript module"),
    (lambda d: _critic(d, raw=b""), "not a TorchScript module"),
    (lambda d: _critic(d, raw=pickle.dumps({"q": [1, 2]})), "not a TorchScript module"),
    (lambda d: _critic(d, meta="{oops"), "critic.json: not valid JSON"),
    (lambda d: _critic(d, meta=[1, 2]), "expected a JSON object, got list"),
    (lambda d: _critic(d, meta={**_META, "obs_dim": "four"}), "obs_dim: expected a positive integer"),
    (lambda d: _critic(d, _WrongInput()), "does not take obs (3), action (2)"),
    (lambda d: _critic(d, _Matrix()), "returns 6 values for 2 rows"),
    (lambda d: _critic(d, meta={**_META, "tasks": ["a", "b", "c"]}), "task 2 ('c')"),
])
def test_bad_critic_artifacts(flat_build, tmp_path, make, match):
    critic = make(tmp_path / "critic")
    assert_one_line_error(run("rescore", flat_build, "--policy", "cuds", "--critic", critic, "-q"), match)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".relabel.lock"}


def _q_files(folder: Path) -> dict[str, Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder.mkdir()
    good = {t: np.zeros(30, np.float32) for t in ("a", "b")}
    np.savez(folder / "good.npz", **good)
    np.save(folder / "good.npy", np.zeros((60, 2), np.float32))
    files = {
        "truncated npz": ("t.npz", (folder / "good.npz").read_bytes()[:200]),
        "random bytes npz": ("r.npz", np.random.default_rng(0).bytes(500)),
        "random bytes npy": ("r.npy", np.random.default_rng(1).bytes(500)),
        "truncated npy": ("t.npy", (folder / "good.npy").read_bytes()[:300]),
        "random bytes parquet": ("r.parquet", np.random.default_rng(2).bytes(500)),
    }
    paths = {}
    for case, (name, data) in files.items():
        (folder / name).write_bytes(data)
        paths[case] = folder / name
    np.savez(folder / "o.npz", a=np.array([{"x": 1}] * 30, dtype=object), b=np.zeros(30))
    np.save(folder / "o.npy", np.array([[None, 1]] * 60, dtype=object), allow_pickle=True)
    np.save(folder / "s.npy", np.array([["x", "y"]] * 60))
    paths.update({"object npz": folder / "o.npz", "object npy": folder / "o.npy", "string npy": folder / "s.npy"})
    for case, column in {"list q": [[1.0]] * 60, "string q": ["1"] * 60}.items():
        path = folder / f"{case.replace(' ', '-')}.parquet"
        pq.write_table(pa.table({"task": ["a"] * 30 + ["b"] * 30, "q": column}), path)
        paths[case] = path
    return paths


_Q_CASES = {
    "truncated npz": "not a readable .npz file of numbers", "random bytes npz": "no arrays of numbers",
    "random bytes npy": "no arrays of numbers", "truncated npy": "not a readable .npy file of numbers",
    "random bytes parquet": "not a Parquet file", "object npz": "no arrays of numbers",
    "object npy": "no arrays of numbers", "string npy": "the array holds <U1 values, expected numbers",
    "list q": "column 'q' is list<element: double>, expected numbers", "string q": "column 'q' is string",
}


@pytest.mark.parametrize("case", list(_Q_CASES))
def test_bad_q_values_files(flat_build, tmp_path, case):
    path = _q_files(tmp_path / "q")[case]
    before = _tree(flat_build)
    line = assert_one_line_error(run("rescore", flat_build, "--policy", "cuds", "--q-values", path, "-q"),
                                 _Q_CASES[case])
    assert line.startswith(f"error: {path}: ")
    assert _tree(flat_build) == before  # no round written


@pytest.mark.parametrize(("args", "match"), [
    (["--format", "parquet", "--weights", "resample", "--seed", "-1"], "--seed -1: expected an integer >= 0"),
    (["--format", "d4rl", "--weights", "resample", "--seed", "-1"], "--seed -1: expected an integer >= 0"),
    (["--format", "hdf5", "--weights", "resample", "--copies", "1000000000"],
     "--copies 1000000000: the export of one task would need about"),
    (["--format", "parquet", "--weights", "resample", "--copies", str(2**62)], f"--copies {2**62}: the export"),
    (["--format", "d4rl", "--weights", "resample", "--copies", str(2**62)], "TB of memory"),
    (["--format", "hdf5", "--copies", "0"], "--copies 0: expected an integer >= 1"),
])
def test_bad_export_options_are_refused_up_front(flat_build, tmp_path, args, match):
    before = _tree(tmp_path)
    assert_one_line_error(run("export", flat_build, "--dest", tmp_path / "x", *args), match)
    assert _tree(tmp_path) == before and not list((tmp_path / "x").rglob("*.*"))


def test_export_never_overwrites_a_file_the_build_tracks(tmp_path):
    spec = flat_spec(tmp_path, write_h5(tmp_path / "src.hdf5", **flat_arrays()),
                     output={"dir": str(tmp_path / "out"), "formats": ["parquet", "hdf5"]})
    assert run("build", spec, "-q").exit_code == 0
    out = tmp_path / "out"
    before = _tree(out)
    for args in (["--format", "hdf5"], ["--format", "hdf5", "--policy", "uds"], ["--format", "hdf5", "--dest", out],
                 ["--format", "d4rl", "--dest", out]):
        result = run("export", out, *args)
        if args[1] == "d4rl":  # OUT/uds/a.hdf5 ... are not the build's: written beside them
            assert result.exit_code == 0, result.output
            continue
        assert_one_line_error(result, "uds.hdf5: would overwrite the build's own file; pass --dest"
                              if "uds" in args else "none.hdf5: would overwrite the build's own file")
    after = _tree(out)
    assert {k: v for k, v in after.items() if k in before} == before
    assert run("inspect", out).exit_code == 0


def test_output_paths_that_are_files(flat_build, tmp_path):
    spec = tmp_path / "flat.yaml"
    blocker = tmp_path / "FILE"
    blocker.write_text("x")
    assert_one_line_error(run("build", spec, "-q", "--out", blocker), "FILE is a file, not a folder")
    assert_one_line_error(run("build", spec, "-q", "--out", blocker / "sub"), "FILE is a file, not a folder")
    assert_one_line_error(run("export", flat_build, "--format", "hdf5", "--dest", blocker),
                          "--dest: " + str(blocker) + " is a file")
    assert blocker.read_text() == "x"


def test_messages_print_literally(flat_build, tmp_path):
    odd = tmp_path / "[exp]"
    shutil.copytree(flat_build, odd)
    (odd / "uds" / "a.parquet").unlink()
    line = assert_one_line_error(run("export", odd, "--format", "hdf5"), "a.parquet: missing")
    assert "[exp]" in line


@pytest.mark.parametrize(("args", "match"), [
    (["--transitions", "1000000000000"], "transitions 1000000000000 is over the limit of 20000000"),
    (["--seed", "-1"], "seed must be an integer >= 0"),
    (["--noise", "nan"], "noise must be a finite number >= 0"),
])
def test_bad_generate_options(tmp_path, args, match):
    assert_one_line_error(run("generate", "pointmaze", "--cache", tmp_path / "c", "-q", *args), match)
    assert not (tmp_path / "c").exists()


def test_generate_cache_that_is_a_file(tmp_path):
    (tmp_path / "FILE").write_text("x")
    args = ["generate", "pointmaze", "--maze", "umaze", "--transitions", "100", "-q"]
    assert_one_line_error(run(*args, "--cache", tmp_path / "FILE" / "sub"), "FILE")
