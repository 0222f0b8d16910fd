"""Export a finished build to another format, reading the Parquet files it wrote.

Parquet is the canonical output (every build writes it); HDF5 and Minari files are made from it
batch by batch, so an export needs neither the source data nor the spec's generators.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from relabel.errors import OutputError
from relabel.writers import discard, publish, temp_name
from relabel.writers.hdf5 import HDF5PolicyFile
from relabel.writers.minari import MinariWriter, minari_id

FORMATS = ("parquet", "hdf5", "minari")


def export_build(
    out: Path,
    fmt: str,
    dest: Path | None = None,
    policies: list[str] | None = None,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> list[str]:
    """Write ``fmt`` files for the chosen policies of a build; returns the paths written.

    Args:
        out: a complete build folder.
        fmt: parquet (a copy under ``dest``), hdf5 (``<dest>/<policy>.hdf5``) or minari (one
            dataset per policy and task under the Minari root ``dest``, default ``OUT/minari``).
        dest: where to write; defaults to ``out`` (``out/minari`` for Minari).
        policies: a subset of the built policies; default all.
    """
    from relabel.api import read_manifest

    if fmt not in FORMATS:
        raise OutputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    manifest = read_manifest(out)
    chosen = policies or list(manifest["policies"])
    unknown = [p for p in chosen if p not in manifest["policies"]]
    if unknown:
        raise OutputError(f"{out}: policy {unknown[0]!r} was not built")
    written: list[str] = []
    for policy in chosen:
        files = manifest["policies"][policy]["files"]["parquet"]
        if fmt == "parquet":
            written += _copy_parquet(out, files, (dest or out) / policy)
        elif fmt == "hdf5":
            written.append(_export_hdf5(out, policy, files, manifest, dest or out, progress))
        else:
            written += _export_minari(out, policy, files, manifest, dest or out / "minari", progress)
    return written


def _copy_parquet(out: Path, files: dict[str, str], dest: Path) -> list[str]:
    paths = []
    for name, rel in files.items():
        final = dest / f"{name}.parquet"
        if final.resolve() == (out / rel).resolve():
            paths.append(str(final))
            continue
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_name(final)
        shutil.copyfile(out / rel, tmp)
        publish(tmp, final)
        paths.append(str(final))
    return paths


def _batches(path: Path, advance: Callable[[int], None] | None):
    for batch in pq.ParquetFile(path).iter_batches(batch_size=262144):
        yield batch
        if advance:
            advance(batch.num_rows)


def _export_hdf5(out: Path, policy: str, files: dict[str, str], manifest: dict[str, Any],
                 dest: Path, progress: Any) -> str:
    h5 = HDF5PolicyFile(dest / f"{policy}.hdf5", {"policy": policy, "spec": manifest["spec"]["name"]})
    try:
        for name, rel in files.items():
            n = pq.ParquetFile(out / rel).metadata.num_rows
            group = h5.task(name, n, manifest["obs_dim"], manifest["act_dim"])
            advance = progress(f"{policy}/{name} -> hdf5", n) if progress else None
            for batch in _batches(out / rel, advance):
                group.write(batch)
            group.close()
        h5.close()
    except BaseException:
        h5.abort()
        raise
    return str(dest / f"{policy}.hdf5")


def _export_minari(out: Path, policy: str, files: dict[str, str], manifest: dict[str, Any],
                   root: Path, progress: Any) -> list[str]:
    paths = []
    for name, rel in files.items():
        dataset_id = minari_id(manifest["spec"]["name"], policy, name)
        w = MinariWriter(root, dataset_id)
        n = pq.ParquetFile(out / rel).metadata.num_rows
        advance = progress(f"{policy}/{name} -> minari", n) if progress else None
        try:
            for batch in _batches(out / rel, advance):
                w.write(batch)
            w.close()
        except BaseException:
            w.abort()
            discard(root / f".{dataset_id}.partial")
            raise
        paths.append(str(root / dataset_id))
    return paths
