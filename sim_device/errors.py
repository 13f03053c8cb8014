"""Exception tree of the ``sim_device`` package.

Everything the simulator raises on purpose derives from :class:`SimError`, so the
CLI can turn it into one clear message and exit status 2. Programming errors
(wrong argument types) stay ``TypeError``/``ValueError``.
"""

from __future__ import annotations


class SimError(Exception):
    """Base of every error raised by the simulated hub."""


class ConfigError(SimError):
    """A simulation setting is out of range or inconsistent (the message names it)."""


class MotionError(SimError):
    """A motion name is unknown or a motion file is malformed (file and line named)."""


class LinkError(SimError):
    """A link (pty, serial device, TCP port, capture file) cannot be opened or written."""
