"""Writing and reading the event log: messages and codec, the MCAP session log, the Rerun sink."""
