"""The error of a bad Zenoh set-up (endpoint, mode, cell name, certificates), shared by config and secure."""

from __future__ import annotations

__all__ = ["ZenohConfigError"]


class ZenohConfigError(ValueError):
    """A bad endpoint, mode or cell name (the message says what to give instead)."""
