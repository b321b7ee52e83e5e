"""The force history of the exam: the arm's state stream as the exam received it, decimated for the log.

:class:`WrenchRecorder` is subscribed to the arm's state stream (``feed``, from whatever thread the
samples arrive on; it only appends). The exam drains it at fixed points of its own loop (after the press,
the recording and the retract replies) into one ``arm.wrench_history`` input
(:class:`~auscultate.logs.messages.WrenchHistory`) per step: blocks of ``block_s`` (20 ms: 50 Hz), each
with the minimum, maximum and mean force magnitude of its samples, so the decimated record keeps every
peak. Samples outside the step (travel between points) are dropped at the next ``start``.
"""

from __future__ import annotations

import math
import threading
from typing import Literal

import numpy as np

from auscultate.logs.messages import ArmState, WrenchHistory

HistoryPhase = Literal["press", "record", "retract"]

#: block length of the decimated history (s): 50 Hz
BLOCK_S = 0.02
#: samples kept per step at most (a 500 Hz stream for 10 min); older ones are dropped first
MAX_SAMPLES = 300_000


class WrenchRecorder:
    """Collects state samples between :meth:`start` and :meth:`drain` (see the module docstring)."""

    def __init__(self, block_s: float = BLOCK_S) -> None:
        if not (math.isfinite(block_s) and block_s > 0):
            raise ValueError(f"block_s={block_s!r} must be a positive number of seconds")
        self.block_s = float(block_s)
        self._lock = threading.Lock()
        self._buf: list[ArmState] = []

    def feed(self, st: ArmState) -> None:
        with self._lock:
            self._buf.append(st)
            if len(self._buf) > MAX_SAMPLES:
                del self._buf[: len(self._buf) - MAX_SAMPLES]

    def start(self) -> None:
        """Forget the samples so far (the step begins now)."""
        with self._lock:
            self._buf = []

    def drain(self, phase: HistoryPhase) -> WrenchHistory | None:
        """The samples since :meth:`start` (or the last drain) as one history message; ``None`` when none came."""
        with self._lock:
            buf, self._buf = self._buf, []
        return decimate(buf, phase, self.block_s)


def decimate(samples: list[ArmState], phase: HistoryPhase, block_s: float = BLOCK_S) -> WrenchHistory | None:
    """Blocks of ``block_s`` with min/max/mean |F|, mean wrench and last pose (samples in time order)."""
    if not samples:
        return None
    t_ns = np.array([s.t_ns for s in samples], dtype=np.int64)
    order = np.argsort(t_ns, kind="stable")
    t_ns = t_ns[order]
    wr = np.array([tuple(s.wrench[:6]) + (0.0,) * (6 - len(s.wrench[:6])) for s in samples], dtype=np.float64)[order]
    pose = np.array([tuple(s.pose[:7]) + (0.0,) * (7 - len(s.pose[:7])) for s in samples], dtype=np.float64)[order]
    contact = np.array([bool(s.in_contact) for s in samples], dtype=bool)[order]
    f = np.sqrt(np.sum(wr[:, :3] ** 2, axis=1))
    step = int(round(block_s * 1e9))
    t0 = int(t_ns[0])
    blk = (t_ns - t0) // step
    starts = np.flatnonzero(np.r_[True, blk[1:] != blk[:-1]])
    ends = np.r_[starts[1:], len(blk)]
    n = (ends - starts).astype(np.int32)
    fin = np.where(np.isfinite(f), f, np.inf)  # a non-finite reading shows as an infinite peak
    return WrenchHistory(
        phase=phase,
        block_s=float(block_s),
        samples=len(samples),
        peak_n=float(np.max(fin)),
        t_s=((t0 + blk[starts] * step) / 1e9).astype(np.float64),
        n=n,
        force_min=np.minimum.reduceat(fin, starts).astype(np.float32),
        force_max=np.maximum.reduceat(fin, starts).astype(np.float32),
        force_mean=(np.add.reduceat(f, starts) / n).astype(np.float32),
        wrench=(np.add.reduceat(wr, starts, axis=0) / n[:, None]).astype(np.float32),
        pose=pose[ends - 1].astype(np.float32),
        in_contact=np.logical_or.reduceat(contact, starts),
    )
