"""The trainer's user-facing errors (bad input, not bugs); every module of ``train`` may raise them."""

from __future__ import annotations


class TrainError(Exception):
    """Base class of the trainer's user-facing errors (bad input, not bugs)."""


class ConfigError(TrainError):
    """A config file or value is invalid; the message names the file and the field."""


__all__ = ["ConfigError", "TrainError"]
