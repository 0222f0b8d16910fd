"""Writers: each takes effective record batches (see ``relabel.table.effective_schema``).

Every writer writes to a temporary name beside the final one and renames when complete, so an
interrupted write never leaves a file under its final name that is incomplete.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Protocol

import pyarrow as pa


class TaskWriter(Protocol):
    """Receives one task's effective rows in order, batch by batch."""

    def write(self, batch: pa.RecordBatch) -> None: ...

    def close(self) -> None: ...

    def abort(self) -> None: ...


def temp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp-{os.getpid()}")


def publish(tmp: Path, final: Path) -> None:
    """Move a completed temp file or folder onto its final name."""
    if final.is_dir() and not final.is_symlink():
        shutil.rmtree(final)
    os.replace(tmp, final)


def discard(tmp: Path) -> None:
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp.exists():
        tmp.unlink()
