"""Deterministic replay of logged sessions: regression tests and audit."""
