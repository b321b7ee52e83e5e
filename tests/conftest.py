"""Test configuration: import ``planning`` first so Open3D runs single-threaded (bitwise-repeatable)."""

import planning  # noqa: F401
