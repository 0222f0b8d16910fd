"""The columnar cache of Minari sources: a build through it writes the files of a build without
it, byte for byte; a later build reads no episode; a damaged entry is never trusted."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

from relabel import api
from relabel.sources import columnar
from relabel.sources import minari as minari_source
from tests.relabel.conftest import point_spec, write_point_minari


def digests(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in (".relabel.lock", "manifest.json")}


def entries(tmp_path):
    return sorted((tmp_path / "cache" / columnar.FOLDER).glob("*.npz"))  # conftest: RELABEL_CACHE


@pytest.fixture(autouse=True)
def _cache_small_datasets(monkeypatch):
    monkeypatch.setattr(columnar, "MIN_SOURCE_BYTES", 0)  # the tests' datasets are tiny


@pytest.fixture
def reads(monkeypatch):
    """How many times a build read the Minari dataset itself."""
    count = {"n": 0}
    real = minari_source.read_minari

    def counted(*args, **kwargs):
        count["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(minari_source, "read_minari", counted)
    return count


def build(tmp_path, source, name):
    folder = tmp_path / name
    folder.mkdir()
    manifest = api.build_file(point_spec(folder, source, output={"dir": str(folder / "out"),
                                                                 "formats": ["parquet", "hdf5", "minari"]}))
    manifest.pop("build_id")
    return json.dumps(manifest).replace(str(folder), "ROOT"), digests(folder / "out")


def test_a_build_through_the_cache_equals_one_without_it(tmp_path, point_source, reads, monkeypatch):
    monkeypatch.setenv(columnar.CACHE_ENV, "0")
    plain = build(tmp_path, point_source, "plain")
    assert reads["n"] == 1 and not entries(tmp_path)
    monkeypatch.delenv(columnar.CACHE_ENV)
    first = build(tmp_path, point_source, "first")  # reads the dataset, stores its columns
    assert reads["n"] == 2 and len(entries(tmp_path)) == 1
    again = build(tmp_path, point_source, "again")  # from the entry alone
    assert reads["n"] == 2
    assert len(plain[1]) > 10
    assert plain == first == again


@pytest.mark.parametrize("damage", ["truncated", "a flipped byte", "empty", "not a zip"])
def test_a_damaged_entry_is_read_again(tmp_path, point_source, reads, damage):
    good = build(tmp_path, point_source, "good")
    (entry,) = entries(tmp_path)
    data = entry.read_bytes()
    damaged = {"truncated": data[: len(data) // 2],
               # inside the first member's values
               "a flipped byte": data[:2000] + bytes([data[2000] ^ 0xFF]) + data[2001:],
               "empty": b"", "not a zip": b"not a zip file"}[damage]
    entry.write_bytes(damaged)
    again = build(tmp_path, point_source, "again")
    assert reads["n"] == 2  # the damaged entry was not trusted: the dataset was read again
    assert again == good
    assert entries(tmp_path) == [entry] and len(entry.read_bytes()) == len(data)  # and written again
    assert columnar.load_entry(entry, "x") is not None


def test_an_entry_of_other_columns_is_not_trusted(tmp_path, point_source):
    build(tmp_path, point_source, "good")
    (entry,) = entries(tmp_path)
    with np.load(entry) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["obs"] = arrays["obs"] + 1  # sound as a file, but not what was read
    with open(entry, "wb") as f:
        np.savez(f, **arrays)
    assert columnar.load_entry(entry, "x") is None


def test_a_dataset_written_again_gets_a_new_entry(tmp_path, point_source, reads):
    build(tmp_path, point_source, "first")
    (old,) = entries(tmp_path)
    shutil.rmtree(tmp_path / "src-root" / "point-random-v0")
    write_point_minari(tmp_path / "src-root", "point-random-v0", seed=5)  # same place, other rows
    again = build(tmp_path, point_source, "again")
    (new,) = entries(tmp_path)  # the old identity's entry is gone
    assert new != old and reads["n"] == 2
    ref_root = tmp_path / "ref-root"
    ref = build(tmp_path, {"kind": "minari", "path": str(write_point_minari(ref_root, "point-random-v0", seed=5))},
                "ref")
    assert again[1] == ref[1]


def test_entries_of_datasets_that_are_gone_are_removed(tmp_path, point_source):
    build(tmp_path, point_source, "first")
    (gone,) = entries(tmp_path)
    stale = gone.with_name("0123456789abcdef-0123456789abcdef.npz")  # an older layout's entry
    stale.write_bytes(b"whatever")
    shutil.rmtree(tmp_path / "src-root")
    other = {"kind": "minari", "path": str(write_point_minari(tmp_path / "other-root", "point-random-v0"))}
    build(tmp_path, other, "other")  # storing its entry sweeps the folder
    (kept,) = entries(tmp_path)
    assert kept not in (gone, stale)


def test_small_datasets_are_read_without_an_entry(tmp_path, point_source, reads, monkeypatch):
    monkeypatch.setattr(columnar, "MIN_SOURCE_BYTES", 1 << 30)
    build(tmp_path, point_source, "first")
    build(tmp_path, point_source, "again")
    assert reads["n"] == 2 and not entries(tmp_path)


def test_no_entry_for_what_is_not_a_local_hdf5_minari_dataset(tmp_path):
    assert columnar.minari_data_folder(None, str(tmp_path / "nowhere")) is None
    assert columnar.minari_data_folder("not/here-v0", None) is None
