"""`train fit` input checks: a run folder that is a file, evaluation episodes from the spec."""

from __future__ import annotations

import json

import pytest
import yaml
from typer.testing import CliRunner

from tests.train.conftest import record_identity
from train.cli import app

runner = CliRunner()


def _set_episodes(out, episodes):
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["spec"]["evaluation"] = {"kind": "maze", "env_id": "PointMaze_UMaze-v3", "episodes": episodes}
    (out / "manifest.json").write_text(json.dumps(manifest))


def test_run_dir_that_is_a_file_is_one_line(fake_out, tmp_path):
    blocker = tmp_path / "FILE"
    blocker.write_text("keep me")
    for run_dir in (blocker, blocker / "sub"):
        result = runner.invoke(app, ["fit", str(fake_out), "--policy", "uds", "--run-dir", str(run_dir)])
        assert result.exit_code == 2
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and "FILE is a file, not a folder" in lines[0], result.output
    assert blocker.read_text() == "keep me"


def test_eval_episodes_come_from_the_spec_unless_the_config_sets_them(fake_out, tmp_path, monkeypatch):
    import train.loop

    seen = []

    def fake_fit(out, policy, cfg, folder, *args, **kwargs):
        seen.append(cfg.eval_episodes)
        raise train.loop.TrainError("stop here")

    monkeypatch.setattr(train.loop, "fit", fake_fit)
    _set_episodes(fake_out, 7)
    args = ["fit", str(fake_out), "--policy", "uds", "--run-dir", str(tmp_path / "run")]
    assert runner.invoke(app, args).exit_code == 2
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump({"eval_episodes": 3}))
    assert runner.invoke(app, [*args, "--config", str(config)]).exit_code == 2
    assert seen == [7, 3]


def test_task_file_with_nan_is_refused_before_training(fake_out):
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    import pytest

    from train.data import DataError, load_dataset

    path = fake_out / "uds" / "bottom.parquet"
    table = pq.read_table(path)
    rewards = table.column("reward").to_numpy().copy()
    rewards[4] = np.nan
    table = table.set_column(table.schema.get_field_index("reward"), "reward", pa.array(rewards))
    pq.write_table(table, path)
    with pytest.raises(DataError, match="bottom.parquet: .* the file was changed"):
        load_dataset(fake_out, "uds")
    record_identity(fake_out)  # as written by a build that got NaN into the file
    with pytest.raises(DataError, match="bottom.parquet: rewards: 1 rows hold NaN or inf, the first is row 4"):
        load_dataset(fake_out, "uds")


def test_manifest_that_is_a_list_or_lacks_policies_is_one_line(fake_out, tmp_path):
    for body in ("[1, 2]", json.dumps({"format_version": 1, "spec": {"name": "x"}, "tasks": ["a"],
                                       "obs_dim": 2, "act_dim": 1})):
        (fake_out / "manifest.json").write_text(body)
        result = runner.invoke(app, ["fit", str(fake_out), "--policy", "uds", "--steps", "1",
                                     "--run-dir", str(tmp_path / "run")])
        assert result.exit_code == 2, result.output
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and "manifest.json: " in lines[0], result.output


def test_config_base_chains_and_refuses_cycles_and_bad_values(tmp_path):
    import pytest

    from train.config import ConfigError, make_config

    (tmp_path / "grid.yaml").write_text("algorithm: iql\nsteps: 40\neval_episodes: 7\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "probe.yaml").write_text("base: ../grid.yaml\neval_episodes: 3\n")
    (tmp_path / "rce.yaml").write_text("base: sub/probe.yaml\nalgorithm: rce\n")
    cfg = make_config("cpu", tmp_path / "rce.yaml")
    assert (cfg.algorithm, cfg.steps, cfg.eval_episodes) == ("rce", 40, 3)

    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nsteps: 5\n")
    with pytest.raises(ConfigError, match=r"a\.yaml: base: b\.yaml is already in this file.s chain of bases"):
        make_config("cpu", tmp_path / "b.yaml")
    (tmp_path / "self.yaml").write_text("base: self.yaml\n")
    with pytest.raises(ConfigError, match="already in this file's chain"):
        make_config("cpu", tmp_path / "self.yaml")
    (tmp_path / "num.yaml").write_text("base: 3\n")
    with pytest.raises(ConfigError, match=r"num\.yaml: base: expected the path of another config file"):
        make_config("cpu", tmp_path / "num.yaml")
    (tmp_path / "gone.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match=r"gone\.yaml: base: .*missing\.yaml is not a file"):
        make_config("cpu", tmp_path / "gone.yaml")


def _one_line(result, match: str) -> str:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and match in lines[0], result.output
    return lines[0]


def _files(root):
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _tiny_config(tmp_path, **changes):
    from tests.train.conftest import TINY_TRAINER

    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump({**{k: list(v) if isinstance(v, tuple) else v for k, v in TINY_TRAINER.items()},
                                    "precision": "fp32", **changes}))
    return path


def test_a_run_folder_that_cannot_be_written_is_one_line(fake_out, tmp_path, monkeypatch):
    import errno

    import train.rundir

    def refuse(path, data):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(train.rundir, "write_bytes", refuse)
    before = _files(fake_out)
    args = ["fit", str(fake_out), "--policy", "uds", "--steps", "2", "--profile", "cpu", "--quiet",
            "--config", str(_tiny_config(tmp_path)), "--run-dir", str(tmp_path / "run")]
    _one_line(runner.invoke(app, args), "run.json: Permission denied")
    assert _files(fake_out) == before


def test_a_full_disk_during_training_is_one_line(fake_out, tmp_path):
    """A real failure: the child process may write files of at most 4 kB (RLIMIT_FSIZE)."""
    import resource
    import signal
    import subprocess
    import sys

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    before = _files(fake_out)
    args = ["fit", str(fake_out), "--policy", "uds", "--steps", "40", "--profile", "cpu", "--quiet",
            "--config", str(_tiny_config(tmp_path)), "--run-dir", str(tmp_path / "run")]
    child = subprocess.run([sys.executable, "-c", "from train.cli import main; main()", *args],
                           preexec_fn=limited, capture_output=True, text=True, timeout=300)
    assert child.returncode == 2, child.stderr[-2000:]
    lines = [ln for ln in child.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'run'}/"), child.stderr[-2000:]
    assert lines[0].endswith(": File too large")  # WHERE: what, the file named
    assert "Traceback" not in child.stderr and "Aborted" not in child.stderr
    assert _files(fake_out) == before


@pytest.mark.parametrize(("changes", "match"), [
    ({"actor_hidden": [100000, 100000]}, "actor_hidden [100000, 100000], critic_hidden [16, 16], batch_per_task 8"),
    ({"critic_hidden": [50000, 50000, 50000]}, "critic_hidden [50000, 50000, 50000]"),
    ({"batch_per_task": 10**9}, "batch_per_task 1000000000: the networks of 1 run(s)"),
])
def test_networks_too_large_for_memory_are_refused_up_front(fake_out, tmp_path, changes, match):
    import resource

    args = ["fit", str(fake_out), "--policy", "uds", "--steps", "2", "--profile", "cpu", "--quiet",
            "--config", str(_tiny_config(tmp_path, **changes)), "--run-dir", str(tmp_path / "run")]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    line = _one_line(runner.invoke(app, args), match)
    assert "B of memory (weights, gradients, optimiser state, a batch's activations)" in line
    assert "available on cpu" in line
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # KiB: nothing allocated
