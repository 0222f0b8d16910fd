"""A write that fails (a full disk, a file-size limit) is one line `WHERE: cannot write (...)`,
exit 2, and nothing under a final name; HDF5 writers discard the file without h5py's teardown
crash. The failures are real: a child process runs the commands under RLIMIT_FSIZE (writes past
the limit fail with EFBIG, as they fail with ENOSPC on a full disk)."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from relabel import api
from tests.relabel.cli_checks import assert_one_line_error, flat_arrays, flat_spec, run, write_h5

LIMIT = 100_000  # bytes: above every small file of the build, below its HDF5 and Parquet files

_CHILD = """
import json, sys
from typer.testing import CliRunner
from relabel.cli import app
results = []
for args in json.loads(sys.argv[1]):
    r = CliRunner().invoke(app, args)
    results.append({"code": r.exit_code, "output": r.output,
                    "exception": None if r.exception is None or isinstance(r.exception, SystemExit)
                    else repr(r.exception)})
print(json.dumps(results))
"""


def _limited() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))


def run_limited(*commands: list[str]) -> list[dict]:
    """Run relabel commands in one child process under the file-size limit; their results."""
    args = json.dumps([[str(a) for a in c] for c in commands])
    child = subprocess.run([sys.executable, "-c", _CHILD, args], preexec_fn=_limited, capture_output=True,
                           text=True, timeout=300)
    assert child.returncode == 0, (child.returncode, child.stderr[-3000:])  # no crash (rc 139), no traceback
    assert "Traceback" not in child.stderr and "HDF5-DIAG" not in child.stderr, child.stderr[-3000:]
    return json.loads(child.stdout.splitlines()[-1])


class _Result:
    def __init__(self, doc: dict):
        self.exit_code, self.output, self.exception = doc["code"], doc["output"], None


@pytest.fixture
def big_build(tmp_path):
    """A build whose task files are over LIMIT (written without the limit)."""
    src = write_h5(tmp_path / "src.hdf5", **flat_arrays(n=8000, length=200))
    spec = flat_spec(tmp_path, src, sharing=[{"kind": "none"}, {"kind": "uds"}])
    api.build_file(spec)
    return tmp_path / "out"


def _final_files(root: Path) -> list[str]:
    """Files under final names (temp names start with a dot)."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts))


def test_exports_on_a_full_disk_are_one_line(big_build, tmp_path):
    dest = tmp_path / "dest"
    commands = {
        "hdf5": ["export", big_build, "--format", "hdf5", "--dest", dest / "h", "-q"],
        "d4rl": ["export", big_build, "--format", "d4rl", "--dest", dest / "d", "-q"],
        "minari": ["export", big_build, "--format", "minari", "--dest", dest / "m", "-q"],
        "parquet": ["export", big_build, "--format", "parquet", "--dest", dest / "p", "--weights", "resample", "-q"],
    }
    results = run_limited(*commands.values())
    for fmt, doc in zip(commands, results, strict=True):
        line = assert_one_line_error(_Result(doc), "cannot write (File too large); nothing was published")
        assert str(dest) in line, (fmt, line)
    assert [f for f in _final_files(dest) if f.endswith((".hdf5", ".parquet"))] == []


def test_build_and_generate_on_a_full_disk_are_one_line(tmp_path):
    src = write_h5(tmp_path / "src.hdf5", **flat_arrays(n=8000, length=200))
    spec = flat_spec(tmp_path, src, sharing=[{"kind": "uds"}],
                     output={"dir": str(tmp_path / "out"), "formats": ["hdf5", "parquet"]})
    build, generate = run_limited(
        ["build", spec, "-q"],
        ["generate", "pointmaze", "--maze", "umaze", "--transitions", "3000", "--cache", tmp_path / "cache", "-q"])
    assert_one_line_error(_Result(build), "cannot write (File too large); nothing was published")
    assert not (tmp_path / "out" / "manifest.json").exists()
    assert_one_line_error(_Result(generate), "cannot write (File too large); nothing was published")
    assert [f for f in _final_files(tmp_path / "cache") if "main_data" in f] == []


def test_a_build_that_cannot_fit_is_refused_before_writing(tmp_path, monkeypatch):
    import relabel.capacity

    spec = flat_spec(tmp_path, write_h5(tmp_path / "src.hdf5", **flat_arrays()))
    monkeypatch.setattr(relabel.capacity, "free_disk", lambda path: 1000)
    line = assert_one_line_error(run("build", spec, "-q"), "the build (285 rows of 65 bytes) would write about 0.0185")
    assert "the disk has 0.001 MB free" in line
    assert not (tmp_path / "out").exists()
