"""The policy registry: one entry per kind, recorded in the manifest, read back by train."""

from __future__ import annotations

import json

import pytest

from relabel.api import read_manifest
from relabel.contract import policy_facts
from relabel.errors import OutputError
from relabel.registry import POLICY_KINDS, REGISTRY, policy_kind
from relabel.spec import parse_spec
from tests.train.conftest import write_fake_out


def spec_with(sharing: list[dict]) -> dict:
    return {
        "name": "t", "source": {"kind": "hdf5", "path": "x.hdf5"}, "tasks": [{"name": "a"}],
        "reward": {"kind": "from_source"}, "split": {"kind": "random_chunks", "n_chunks": 2},
        "sharing": sharing, "output": {"dir": "out"},
    }  # fmt: skip


def test_every_registered_kind_is_a_spec_policy_with_its_params_model():
    required = {"uds_filtered": {"success_rate": 0.5}}  # parameters without a default
    spec = parse_spec(spec_with([{"kind": k, **required.get(k, {})} for k in POLICY_KINDS]))
    for p in spec.sharing:
        assert type(p) is REGISTRY[p.kind].params


def test_unknown_kind_lists_the_registered_ones():
    with pytest.raises(KeyError, match="known: none, all, uds"):
        policy_kind("nope")


def test_policy_facts_come_from_the_manifest(tmp_path):
    out = write_fake_out(tmp_path / "out")
    manifest = json.loads((out / "manifest.json").read_text())
    assert policy_facts(manifest, "uds").model_dump() == REGISTRY["uds"].facts()
    # The recorded facts, not the kind's registry entry, say what the policy is.
    manifest["policies"]["uds"]["facts"] = {**REGISTRY["uds"].facts(), "name": "Mine"}
    assert policy_facts(manifest, "uds").name == "Mine"
    # A policy without recorded facts is not read at all: rebuild.
    del manifest["policies"]["uds"]["facts"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match=r"manifest.json: policies.uds.facts: missing; rebuild the folder"):
        read_manifest(out)


def test_train_reads_rescored_from_the_build(tmp_path):
    from train.loop import is_rescored

    out = write_fake_out(tmp_path / "out")
    assert not is_rescored(out, "uds")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["policies"]["uds"]["facts"] = {**REGISTRY["uds"].facts(), "rescored": True}
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert is_rescored(out, "uds")


def test_paper_names_of_the_reward_learning_baselines():
    assert REGISTRY["reward_predictor"].name == "Reward Predictor" and REGISTRY["reward_predictor"].needs_model
    vice = REGISTRY["vice"]
    assert vice.name == "VICE" and vice.rescored and vice.round_columns == ("reward",)
