"""The build contract (relabel/contract.py): one typed model of the manifest and its round records,
read and written by relabel and train alike; round trips exact; older formats refused (rebuild)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relabel import api
from relabel.contract import (
    FORMAT_VERSION,
    Manifest,
    RoundRecord,
    newest_round,
    parse_rounds,
    policy_facts,
    read_manifest,
    sharing_params,
    write_manifest,
)
from relabel.errors import OutputError
from relabel.policies import ShareCUDS
from relabel.registry import REGISTRY
from tests.relabel.cli_checks import flat_arrays, flat_spec, write_h5


@pytest.fixture
def rescored(tmp_path):
    """A flat build whose cuds has one round, made from a Q-values file."""
    spec = flat_spec(tmp_path, write_h5(tmp_path / "src.hdf5", **flat_arrays()),
                     sharing=[{"kind": "none"}, {"kind": "cuds", "percentile": 40}])
    out = tmp_path / "out"
    api.build_file(spec)
    manifest = api.read_manifest(out)
    rng = np.random.default_rng(0)
    q = {t: rng.normal(size=s["rows_own"] + s["rows_shared"]).astype(np.float32)
         for t, s in manifest["policies"]["cuds"]["tasks"].items()}
    np.savez(tmp_path / "q.npz", **q)
    api.rescore(out, "cuds", q_values=tmp_path / "q.npz")
    return out


def test_a_manifest_read_and_written_again_is_the_same_file(rescored):
    before = (rescored / "manifest.json").read_bytes()
    model = read_manifest(rescored)
    assert isinstance(model, Manifest) and model.format_version == FORMAT_VERSION
    write_manifest(rescored, model)
    assert (rescored / "manifest.json").read_bytes() == before


def test_facts_parameters_and_rounds_come_out_typed(rescored):
    manifest = api.read_manifest(rescored)
    params = sharing_params(manifest, "cuds")
    assert isinstance(params, ShareCUDS) and params.percentile == 40.0 and isinstance(params.percentile, float)
    assert sharing_params(read_manifest(rescored), "cuds") == params
    assert sharing_params(manifest, "uds") is None  # not in the spec
    assert policy_facts(manifest, "cuds").model_dump() == REGISTRY["cuds"].facts()
    records = parse_rounds(manifest["policies"]["cuds"]["rounds"], rescored / "manifest.json")
    assert [r.round for r in records] == [1] and newest_round(records) == 1 and newest_round([]) == 0
    assert set(records[0].file_identity or {}) == {"a.parquet", "b.parquet"}
    assert records[0].tau_ema("a") == manifest["policies"]["cuds"]["rounds"][0]["tasks"]["a"]["tau_ema"]


@pytest.mark.parametrize(("edit", "match"), [
    (lambda m: m.__setitem__("format_version", 1), "format_version 1, this tool reads 2; rebuild the folder"),
    (lambda m: m["policies"]["cuds"].pop("facts"), "policies.cuds.facts: missing; rebuild the folder"),
    (lambda m: m["spec"]["sharing"][1].__setitem__("percentile", 101), r"spec.sharing.1.cuds.percentile: "),
    (lambda m: m.__setitem__("obs_dim", "3"), "obs_dim: should be a valid integer; rebuild the folder"),
    (lambda m: m.__setitem__("extra", 1), "extra: Extra inputs are not permitted; rebuild the folder"),
])
def test_a_manifest_off_the_contract_is_one_line(rescored, edit, match):
    manifest = json.loads((rescored / "manifest.json").read_text())
    edit(manifest)
    (rescored / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match=match) as err:
        api.read_manifest(rescored)
    assert "\n" not in str(err.value)


def test_round_records_are_strict(tmp_path):
    assert RoundRecord.model_validate({"round": 2}).dump() == {"round": 2}
    for bad in ({"round": "2"}, {"round": True}, {"round": 0}, {"round": 1, "tasks": {"a": 5}}, {"rnd": 1}):
        with pytest.raises(OutputError, match="not a list of round records"):
            parse_rounds([bad], tmp_path / "rounds.json")
