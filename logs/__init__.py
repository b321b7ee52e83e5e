"""Writing and reading the event log: messages and codec, the MCAP session log, the Rerun view.

Importing the package registers every message type of :mod:`auscultate.logs.messages` with the codec,
so that any module of it can decode any event.
"""

from auscultate.logs import messages as messages  # noqa: F401  (registers every message type)
