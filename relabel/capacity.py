"""What this machine can hold: memory available and disk free, against estimates of what a job
needs, so that a job that cannot fit is refused before it starts (one line with the estimate)
instead of failing half-way (an allocation error, a full disk).

Estimates are upper bounds from row counts and shapes: a row of an effective dataset holds
``obs``, ``next_obs`` (float32 x obs_dim each), ``action`` (float32 x act_dim) and scalars::

    row bytes = 4 * (2 * obs_dim + act_dim) + SCALAR_BYTES
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

#: reward f32, terminal, timeout, weight f32, shared, source_task i16, episode i64, step i32, row i64
SCALAR_BYTES = 4 + 1 + 1 + 4 + 1 + 2 + 8 + 4 + 8
#: a views build's label row: row i64, reward f32, terminal, timeout, weight f32, shared, source_task i16
LABEL_BYTES = 8 + 4 + 1 + 1 + 4 + 1 + 2


def row_bytes(obs_dim: int, act_dim: int) -> int:
    """Bytes of one effective row, uncompressed (the module docstring)."""
    return 4 * (2 * obs_dim + act_dim) + SCALAR_BYTES


def size_text(n: float) -> str:
    """Bytes in words: ``1.5 GB``, ``12 MB``, ``5.5e+03 TB``."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 1e6:.3g} MB"


def available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable``; else the free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def free_disk(path: Path) -> int:
    """Bytes free on the filesystem that holds ``path`` (or its nearest existing parent)."""
    for p in (Path(path).absolute(), *Path(path).absolute().parents):
        if p.exists():
            return shutil.disk_usage(p).free
    return shutil.disk_usage("/").free


def memory_problem(needed: float, what: str) -> str | None:
    """None when ``needed`` bytes fit in the memory available, else why not (one line)."""
    have = available_memory()
    if needed <= have:
        return None
    return f"{what} would need about {size_text(needed)} of memory, {size_text(have)} is available"


def disk_problem(path: Path, needed: float, what: str) -> str | None:
    """None when ``needed`` bytes fit on the disk of ``path``, else why not (one line)."""
    have = free_disk(path)
    if needed <= have:
        return None
    return f"{what} would write about {size_text(needed)}, the disk has {size_text(have)} free"
