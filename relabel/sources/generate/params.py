"""Validation of generator parameters: one-line ``ValueError`` messages naming the parameter."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable, Mapping
from typing import Any

#: The most transitions (or steps per episode) one generated dataset may have. Generation and
#: a build hold the whole dataset in memory, roughly BYTES_PER_TRANSITION each, so a larger
#: request is refused before anything is allocated.
MAX_TRANSITIONS = 20_000_000
BYTES_PER_TRANSITION = 200
_SIZES = ("transitions", "episode_steps")
#: Seeds and other integers beyond this overflow numpy's int64.
MAX_INT = 2**62


def check_params(
    generator: str,
    params: Mapping[str, Any],
    *,
    choices: Mapping[str, tuple[str, ...]] | None = None,
    positive_ints: Iterable[str] = (),
    nonnegative_ints: Iterable[str] = (),
    nonnegative_floats: Iterable[str] = (),
    defaults: Mapping[str, Any] | None = None,
    maximums: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Return ``params`` with defaults filled in, every value checked and normalised.

    Every name in ``choices``, ``positive_ints``, ``nonnegative_ints`` and ``nonnegative_floats``
    is a known parameter; those without a default are required. Unknown names are an error.
    ``maximums`` bounds floats whose sane range the generator knows (action noise).
    """
    if not isinstance(params, Mapping):
        raise ValueError(f"{generator}: parameters must be a mapping, got {type(params).__name__}")
    choices, defaults = choices or {}, defaults or {}
    positive_ints, ints = tuple(positive_ints), tuple(nonnegative_ints)
    floats = tuple(nonnegative_floats)
    known = (*choices, *positive_ints, *ints, *floats)
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ValueError(f"{generator}: unknown parameter {unknown[0]!r} "
                         f"(expected: {', '.join(known)})")
    merged = {**defaults, **params}
    missing = [name for name in known if name not in merged]
    if missing:
        raise ValueError(f"{generator}: missing parameter {missing[0]!r}")
    out: dict[str, Any] = {}
    for name, allowed in choices.items():
        value = merged[name]
        if value not in allowed:
            raise ValueError(f"{generator}: {name} must be one of {', '.join(allowed)}; "
                             f"got {value!r}")
        out[name] = str(value)
    for name in (*positive_ints, *ints):
        value = _as_int(generator, name, merged[name])
        if name in positive_ints and value <= 0:
            raise ValueError(f"{generator}: {name} must be a positive integer, got {value}")
        if value < 0:
            raise ValueError(f"{generator}: {name} must be an integer >= 0, got {value}")
        _check_size(generator, name, value)
        out[name] = value
    for name in floats:
        raw = merged[name]
        number = float(raw) if isinstance(raw, numbers.Real) and not isinstance(raw, bool) else -1
        if not (math.isfinite(number) and number >= 0):
            raise ValueError(f"{generator}: {name} must be a finite number >= 0, got {raw!r}")
        top = (maximums or {}).get(name)
        if top is not None and number > top:
            raise ValueError(f"{generator}: {name} {raw!r} is over the limit of {top:g}")
        out[name] = number
    return dict(sorted(out.items()))


def param_checker(generator: str, **rules: Any) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    """A generator's ``normalize_params``: ``check_params`` with its name and ``rules`` bound.

    ``rules`` are ``check_params``' keyword arguments (``choices``, ``positive_ints``, ...).
    """

    def normalize_params(params: Mapping[str, Any]) -> dict[str, Any]:
        """Check generator parameters and fill defaults; raises ``ValueError`` (one line) on bad input."""
        return check_params(generator, params, **rules)

    return normalize_params


def _check_size(generator: str, name: str, value: int) -> None:
    if name in _SIZES and value > MAX_TRANSITIONS:
        gb = value * BYTES_PER_TRANSITION / 1e9
        raise ValueError(f"{generator}: {name} {value} is over the limit of {MAX_TRANSITIONS} "
                         f"(it would need about {gb:.3g} GB of memory)")
    if value > MAX_INT:
        raise ValueError(f"{generator}: {name} {value} is over the limit of {MAX_INT}")


def _as_int(generator: str, name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{generator}: {name} must be an integer, got {value!r}")
    return int(value)
