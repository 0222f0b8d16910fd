"""Spec loading: every file in specs/ loads, and each bad spec gets its exact one-line error."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from relabel.errors import SpecError
from relabel.spec import load_spec, parse_spec

SPECS = sorted((Path(__file__).parents[2] / "specs").glob("*.yaml"))

BASE = {
    "name": "x",
    "source": {"kind": "minari", "dataset_id": "relabel/point-v0"},
    "observation": ["observation"],
    "tasks": [{"name": "a", "goal": [1, 2]}, {"name": "b", "goal": [0, 0]}],
    "reward": {"kind": "goal_reached", "radius": 0.5},
    "split": {"kind": "random_chunks", "n_chunks": 10},
    "sharing": [{"kind": "none"}, {"kind": "uds"}],
    "output": {"dir": "runs/x"},
}


def _with(path: str, value) -> dict:
    """BASE with one field set (value None deletes it); path like 'tasks.1.goal'."""
    spec = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node = spec
    for p in parents:
        node = node[int(p)] if p.isdigit() else node[p]
    key = int(last) if last.isdigit() else last
    if value is None:
        del node[key]
    else:
        node[key] = value
    return spec


@pytest.mark.parametrize("path", SPECS, ids=[p.name for p in SPECS])
def test_every_shipped_spec_loads(path):
    spec = load_spec(path)
    assert spec.tasks and spec.sharing


def test_specs_folder_is_not_empty():
    assert len(SPECS) >= 1


BAD = [
    (_with("tasks.1.goal", [1, 2, 3]), "x.yaml: tasks[1].goal: expected 2 numbers, got 3"),
    (_with("source.kind", "s3"), "x.yaml: source: unknown kind 's3' (expected one of 'minari', 'hdf5', 'generate')"),
    (_with("source.dataset_id", None), "x.yaml: source: give exactly one of dataset_id or path"),
    (_with("tasks.1.name", "a"), "x.yaml: tasks: duplicate task name 'a'"),
    (_with("colour", "red"), "x.yaml: colour: unknown field"),
    (_with("split.n_chunks", 0), "x.yaml: split.n_chunks: should be greater than 0"),
    (_with("sharing.1", {"kind": "cuds", "tau_floor": 0.5, "tau_ceiling": 0.2}),
     "x.yaml: sharing[1]: tau_ceiling (0.2) is below tau_floor (0.5)"),
    (_with("sharing.1", {"kind": "cuds", "tau_min": 1}),
     "x.yaml: sharing[1]: tau_min was replaced by tau_floor, a fraction of the critic's value scale "
     "(the std of Q over the task's own rows); default 0.01"),
    (_with("tasks.0.goal", None), "x.yaml: tasks[0].goal: missing: this reward/split needs goals"),
    (_with("reward.radius", -1), "x.yaml: reward.radius: should be greater than 0"),
    (_with("output.formats", ["csv"]), "x.yaml: output.formats[0]: should be 'parquet', 'hdf5' or 'minari'"),
    (_with("output.formats", ["hdf5"]),
     "x.yaml: output.formats: parquet is required: it is the format the other formats export from"),
    (_with("split", {"kind": "per_source"}), "x.yaml: source: a per_source split takes sources under each task"),
    (_with("sharing.1", {"kind": "uds", "percentile": 3}), "x.yaml: sharing[1].percentile: unknown field"),
    (_with("sharing", [{"kind": "uds"}, {"kind": "uds"}]), "x.yaml: sharing: policy 'uds' listed twice"),
    (_with("reward", {"kind": "goal_reached", "radius": 1, "position": [0, 3]}),
     "x.yaml: reward.position: expected [start, stop] with stop - start == 2"),
    (_with("name", None), "x.yaml: name: missing"),
    ({**_with("reward", {"kind": "goal_reached", "radus": 0.5})},
     "x.yaml: reward.radus: unknown field (did you mean 'radius'?)"),
    ({**{k: v for k, v in BASE.items() if k != "sharing"}, "sharng": BASE["sharing"]},
     "x.yaml: sharng: unknown field (did you mean 'sharing'?)"),
    (_with("tasks.0.name", "a b"),
     "x.yaml: tasks[0].name: 'a b' is not a valid task name (letters, digits, '-', '_', '.')"),
    (_with("evaluation", {"kind": "metaworld", "envs": {"a": "door-open-v3"}}),
     "x.yaml: evaluation.envs: no environment for task 'b'"),
]


@pytest.mark.parametrize(("spec", "line"), BAD, ids=[line.split(": ", 1)[1][:40] for _, line in BAD])
def test_bad_spec_error_line(tmp_path, spec, line):
    path = tmp_path / "x.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert str(info.value) == f"{tmp_path}/{line}"


def test_yaml_syntax_error_names_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\ntasks: [a, b\n")
    with pytest.raises(SpecError, match=r"broken.yaml: invalid YAML: line \d+"):
        load_spec(path)


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match="nope.yaml: cannot read"):
        load_spec(tmp_path / "nope.yaml")


def test_content_hash_ignores_output_and_tracks_data():
    a = parse_spec(BASE)
    b = parse_spec(_with("output.dir", "elsewhere"))
    c = parse_spec(_with("split.seed", 7))
    assert a.content_hash() == b.content_hash() != c.content_hash()
