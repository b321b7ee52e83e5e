"""Test configuration: import ``planning`` first so Open3D runs single-threaded (bitwise-repeatable)."""

import auscultate.planning  # noqa: F401
