"""A fake exam that takes real wall time (for the SIGKILL test): ``python -m tests.slow_exam OUT.mcap``.

Prints ``<seq> <monotonic seconds>`` to stdout after every event written, so the test knows what was
written and when.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from auscultate.adapters.contracts import SimClock
from auscultate.logs.mcap_log import SessionLog
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import Exam
from tests.fakes import FakeStethoscope, fake_components, fake_devices


class SlowStethoscope(FakeStethoscope):
    def record(self, req):  # type: ignore[no-untyped-def]
        time.sleep(0.3)
        return super().record(req)


def main() -> None:
    path = Path(sys.argv[1])
    clock = SimClock()
    devices, arm = fake_devices(clock)
    devices.stethoscope = SlowStethoscope(clock, arm)
    cfg = ExamConfig()
    with SessionLog(path, {"exam": {"session_id": "kill", "seed": "1"}, "protocol": {"config": cfg.to_json()}}) as log:

        def write(ev):  # type: ignore[no-untyped-def]
            log.write(ev)
            print(ev.seq, time.monotonic(), flush=True)

        Exam(cfg, devices, clock, seed=1, session_id="kill", components=fake_components(), on_event=write).run()


if __name__ == "__main__":
    main()
