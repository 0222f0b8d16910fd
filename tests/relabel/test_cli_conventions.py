"""One set of CLI conventions for relabel and train: -q/--quiet everywhere, choices in help,
errors as one line with nothing before them, tables that never cut data, no silent options."""

from __future__ import annotations

import io
import warnings

import pytest
import typer
from rich.console import Console
from typer.testing import CliRunner

from relabel import cli as relabel_cli
from train.cli import app as train_app

runner = CliRunner()


def commands(app: typer.Typer) -> dict:
    """Every command of a Typer app by name (sub-apps' as ``group command``)."""
    group = typer.main.get_command(app)
    found = {}
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            found.update({f"{name} {sub}": c for sub, c in command.commands.items()})
        else:
            found[name] = command
    return found


@pytest.mark.parametrize("tool", ["relabel", "train"])
def test_every_quiet_option_is_dash_q_and_has_help(tool):
    app = relabel_cli.app if tool == "relabel" else train_app
    quiet = {name: p for name, c in commands(app).items() for p in c.params if p.name == "quiet"}
    assert quiet, "no command has --quiet"
    for name, param in quiet.items():
        assert sorted(param.opts) == ["--quiet", "-q"] and not param.secondary_opts, name  # no --no-quiet
        assert param.help == "No progress bars.", name


@pytest.mark.parametrize("tool, command", [("relabel", "build"), ("relabel", "rescore"), ("train", "compare")])
def test_engine_help_shows_its_choices(tool, command):
    app = relabel_cli.app if tool == "relabel" else train_app
    result = runner.invoke(app, [command, "--help"], terminal_width=200)
    assert "<local|ray>" in result.output


def test_a_bad_engine_is_the_librarys_one_line_error(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text("name: x\n")
    result = runner.invoke(relabel_cli.app, ["rescore", str(tmp_path), "--policy", "cuds", "--engine", "spark"])
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output


@pytest.mark.parametrize("args", [["export", "NOPE", "--format", "nope"], ["build", "NOPE.yaml"],
                                  ["rescore", "NOPE", "--policy", "cuds"]])
def test_no_blank_line_before_an_error(args):
    result = runner.invoke(relabel_cli.app, args)  # progress bars on: none was started
    assert result.exit_code == 2 and result.output.startswith("error: "), repr(result.output)


def test_train_eval_refuses_zero_episodes_in_one_line(tmp_path):
    result = runner.invoke(train_app, ["eval", str(tmp_path), "--episodes", "0"])
    assert result.exit_code == 2
    assert result.output == "error: --episodes 0: expected at least 1 episode per task\n"


def test_piped_tables_are_csv_and_cut_nothing(capsys):
    name = "a-very-long-task-name-" * 4
    relabel_cli._show("title", ["policy", "task", "own"], [["uds", name, "12"]])  # capsys: not a terminal
    assert capsys.readouterr().out.splitlines() == ["# title", "policy,task,own", f"uds,{name},12"]


@pytest.mark.parametrize("width", [40, 200])
def test_terminal_tables_follow_the_width_and_fold_long_cells(monkeypatch, width):
    buffer = io.StringIO()
    monkeypatch.setattr(relabel_cli, "out", Console(file=buffer, force_terminal=True, width=width, color_system=None))
    name = "bottom-right-corner-of-the-large-maze"
    relabel_cli._show("title", ["policy", "task", "own r sum", "shared r sum"], [["uds", name, "12", "0"]])
    text = buffer.getvalue()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= width
    folded = "".join(line.split("│")[2].strip() for line in text.splitlines() if line.count("│") > 2)
    assert name in folded  # every character of the cell is there, over as many lines as it takes


def test_the_antmaze_out_of_date_note_is_not_printed():
    from train.envs import make_maze_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2):
            make_maze_env("AntMaze_Medium-v4", 5).close()
    assert not [w for w in caught if "out of date" in str(w.message)]


def test_build_and_inspect_say_when_the_data_is_generated(tmp_path, point_source):
    from relabel import api
    from tests.relabel.conftest import point_spec

    spec = point_spec(tmp_path, point_source, output={"dir": str(tmp_path / "out"), "formats": ["parquet"]},
                      sharing=[{"kind": "uds"}])
    manifest = api.build_file(spec)
    assert manifest["source_data"] == {"generated": False, "note": "read from minari data"}
    result = runner.invoke(relabel_cli.app, ["inspect", str(tmp_path / "out")])
    assert "data: read from minari data" in result.output
    generated = point_spec(tmp_path, {"kind": "generate", "generator": "antmaze-shaped",
                                      "params": {"maze": "medium", "transitions": 2000, "seed": 0}},
                           sharing=[{"kind": "uds"}], reward={"kind": "goal_reached", "radius": 0.5,
                                                             "position": "achieved_goal"})
    result = runner.invoke(relabel_cli.app, ["build", str(generated), "--dry-run"])  # generates nothing
    said = " ".join(result.output.split())
    assert result.exit_code == 0, result.output
    assert "data: generated data: relabel's antmaze-shaped generator" in said
    assert "a stand-in, not a published dataset" in said
