"""Writers: each takes effective record batches (see ``relabel.table.effective_schema``).

Every writer writes to a temporary name beside the final one and renames when complete, so an
interrupted write never leaves a file under its final name that is incomplete.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Protocol

import pyarrow as pa

from relabel.errors import OutputError


class TaskWriter(Protocol):
    """Receives one task's effective rows in order, batch by batch."""

    def write(self, batch: pa.RecordBatch) -> None: ...

    def close(self) -> None: ...

    def abort(self) -> None: ...


def write_all(writer: TaskWriter, batches: Iterable[pa.RecordBatch]) -> None:
    """Write every batch, then close; on any failure (an interrupt too) abort and re-raise."""
    try:
        for batch in batches:
            writer.write(batch)
        writer.close()
    except BaseException:
        writer.abort()
        raise


def temp_name(final: Path) -> Path:
    """``.<name>.tmp-<pid>``: the pid lets a later run tell a killed writer's leftovers."""
    return final.with_name(f".{final.name}.tmp-{os.getpid()}")


_TEMP = re.compile(r"^\..+\.tmp-(\d+)$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def remove_stale_temps(folder: Path, recursive: bool = False) -> list[Path]:
    """Remove temp entries (see :func:`temp_name`) whose writing process is dead.

    A killed writer (``kill -9``) leaves its temp file or folder behind; a live writer's are
    kept. Returns what was removed.
    """
    if not folder.is_dir():
        return []
    removed = []
    walk = os.walk(folder) if recursive else [(str(folder), os.listdir(folder), [])]
    for parent, dirs, files in walk:
        for name in [*dirs, *files]:
            m = _TEMP.match(name)
            if m and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
                discard(Path(parent) / name)
                removed.append(Path(parent) / name)
        if recursive:
            dirs[:] = [d for d in dirs if not _TEMP.match(d)]
    return removed


def publish(tmp: Path, final: Path) -> None:
    """Move a completed temp file or folder onto its final name."""
    if final.is_dir() and not final.is_symlink():
        shutil.rmtree(final)
    os.replace(tmp, final)


def write_bytes(path: Path, data: bytes) -> None:
    """Write a small file whole: temp name beside it, fsync, rename (JSON records, checkpoints)."""
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:  # a failed write names no file: name the one being written
        discard(tmp)
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    except BaseException:
        discard(tmp)
        raise
    publish(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically: temp name, fsync, rename."""
    write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def make_folder(path: Path, what: str) -> Path:
    """Create ``path`` (and parents) as a folder; OutputError when a file stands in the way."""
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise OutputError(f"{path}: {what}: {p} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: {what}: cannot create the folder ({exc.strerror})") from None
    return path


def discard(tmp: Path) -> None:
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp.exists():
        tmp.unlink()
