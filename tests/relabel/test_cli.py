"""The relabel CLI: help everywhere, one-line errors with exit code 2, build -> inspect."""

from __future__ import annotations

import pytest
import yaml
from typer.testing import CliRunner

from relabel.cli import app
from tests.relabel.conftest import point_spec

runner = CliRunner()
COMMANDS = ["build", "inspect", "rescore", "export", "version"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command):
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output


def test_bad_spec_is_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"name": "x", "tasks": [{"name": "a", "goal": [1, 2, 3]}]}))
    result = runner.invoke(app, ["build", str(path), "--quiet"])
    assert result.exit_code == 2
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1
    assert "bad.yaml: tasks[0].goal: expected 2 numbers, got 3" in lines[0]
    assert "Traceback" not in result.output


def test_missing_minari_dataset_without_download(tmp_path):
    spec = point_spec(tmp_path, {"kind": "minari", "dataset_id": "D4RL/antmaze/medium-play-v1"})
    result = runner.invoke(app, ["build", str(spec), "--quiet"])
    assert result.exit_code == 2
    assert "not in the local root" in result.output
    assert "--download" in result.output
    assert len([ln for ln in result.output.splitlines() if ln.strip()]) == 1


def test_build_then_inspect(tmp_path, point_source):
    spec = point_spec(tmp_path, point_source)
    result = runner.invoke(app, ["build", str(spec), "--quiet"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["inspect", str(tmp_path / "out")])
    assert result.exit_code == 0
    for word in ("uds", "none", "all", "g0", "g2"):
        assert word in result.output


def test_dry_run_and_out_override(tmp_path, point_source):
    spec = point_spec(tmp_path, point_source)
    result = runner.invoke(app, ["build", str(spec), "--dry-run"])
    assert result.exit_code == 0 and "dry run" in result.output
    assert not (tmp_path / "out").exists()
    result = runner.invoke(app, ["build", str(spec), "--quiet", "--out", str(tmp_path / "elsewhere")])
    assert result.exit_code == 0
    assert (tmp_path / "elsewhere" / "manifest.json").exists()


def test_inspect_incomplete_build(tmp_path):
    (tmp_path / "half").mkdir()
    result = runner.invoke(app, ["inspect", str(tmp_path / "half")])
    assert result.exit_code == 2
    assert "did not complete" in result.output


def test_version_option_of_both_tools():
    from relabel import __version__
    from train.cli import app as train_app

    for tool, expected in ((app, f"relabel {__version__} (format "), (train_app, f"train (relabel {__version__})")):
        result = CliRunner().invoke(tool, ["--version"])
        assert result.exit_code == 0 and result.output.startswith(expected)
