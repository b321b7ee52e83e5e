"""Devices over Zenoh: session config, the device server, the device clients and the CLI (docs/zenoh.md)."""
