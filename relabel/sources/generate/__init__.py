"""Built-in datasets generated locally: PointMaze play data, Meta-World door/drawer data and
small AntMaze-shaped test data, each written as a Minari dataset and cached by parameters.

``ensure_dataset(generator, params)`` is the entry point; the ``generate_*`` functions write a
dataset into a given Minari root without caching. Environments and simulators are imported
only when a generator runs.
"""

from __future__ import annotations

from relabel.sources.generate.cache import (
    GENERATOR_NAMES,
    GENERATOR_VERSION,
    cache_key,
    dataset_path_if_cached,
    default_cache_root,
    ensure_dataset,
)

__all__ = [
    "GENERATOR_NAMES",
    "GENERATOR_VERSION",
    "cache_key",
    "dataset_path_if_cached",
    "default_cache_root",
    "ensure_dataset",
]
