"""The guidance core's one error type for bad input values (a trajectory, a yaw schedule, gains):
:class:`ConfigError`, which :mod:`companion.config` raises for files too."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config file is missing a key, has a value of the wrong type, or a value out of range."""
