"""Config files: flat keys and nested algorithm sections mean the same, the config class comes
from the registry of algorithms."""

from __future__ import annotations

import pytest

from train.algos import REGISTRY, algorithm
from train.config import ConfigError, config_class, make_config


def write(tmp_path, text: str, name: str = "c.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_algorithms_section_is_in_the_config_class():
    fields = set(config_class().model_fields)
    for name in REGISTRY:
        assert set(algorithm(name).settings.model_fields) <= fields, name


@pytest.mark.parametrize(("nested", "flat"), [
    ("iql:\n  iql_expectile: 0.9\n", {"iql_expectile": 0.9}),
    ("iql:\n  expectile: 0.9\n", {"iql_expectile": 0.9}),
    ("cql:\n  n_sampled_actions: 4\n  alpha: 1.0\n", {"n_sampled_actions": 4, "cql_alpha": 1.0}),
    ("td3bc:\n  alpha: 1.0\n  policy_delay: 3\n", {"td3bc_alpha": 1.0, "td3bc_policy_delay": 3}),
])  # fmt: skip
def test_a_nested_section_equals_its_flat_keys(tmp_path, nested, flat):
    got = make_config("cpu", write(tmp_path, nested))
    assert got == make_config("cpu", **flat)


def test_a_child_file_keeps_the_base_files_section_keys(tmp_path):
    write(tmp_path, "cql:\n  cql_alpha: 1.0\n  n_sampled_actions: 4\n", "base.yaml")
    child = write(tmp_path, "base: base.yaml\ncql:\n  cql_alpha: 2.0\n")
    cfg = make_config("cpu", child)
    assert (cfg.cql_alpha, cfg.n_sampled_actions) == (2.0, 4)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("text", "match"), [
    ("iql:\n  cql_alpha: 1.0\n", r"iql\.cql_alpha: not a setting of iql"),
    ("cql_alpha: 1.0\ncql:\n  cql_alpha: 2.0\n", r"cql\.cql_alpha: cql_alpha is also given as a flat key"),
    ("td3bc:\n  discount: 0.9\n", r"td3bc\.discount: not a setting of td3bc"),
])  # fmt: skip
def test_a_bad_section_names_the_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        make_config("cpu", write(tmp_path, text))
