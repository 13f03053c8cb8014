"""Exception tree of the ``gateway`` package.

Everything the gateway raises on purpose derives from :class:`GatewayError`; errors from
the driver, the solver or Zenoh are re-typed here at the boundary (with ``from``).
"""

from __future__ import annotations


class GatewayError(Exception):
    """Base of every error raised on purpose by the gateway."""


class ConfigError(GatewayError):
    """The configuration is invalid; the message starts with the offending key."""


class ZenohError(GatewayError):
    """The Zenoh session could not be configured or opened."""


class RecordError(GatewayError):
    """The raw-byte recorder cannot write its directory."""


class CaptureError(GatewayError):
    """A capture file or record directory to replay cannot be read."""
