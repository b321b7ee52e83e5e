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
from array import array
from typing import Literal

import numpy as np

from auscultate.logs.messages import ArmState, WrenchHistory

HistoryPhase = Literal["press", "record", "retract"]

#: block length of the decimated history (s): 50 Hz
BLOCK_S = 0.02
#: samples taken per step at most (a 500 Hz stream for 10 min); later ones are not counted
MAX_SAMPLES = 300_000


class WrenchRecorder:
    """Collects state samples between :meth:`start` and :meth:`drain` (see the module docstring).

    ``feed`` folds each sample into its block at once (a few microseconds, on the stream's thread; no
    sample is kept), so a drain only turns at most a few hundred blocks into arrays."""

    def __init__(self, block_s: float = BLOCK_S) -> None:
        if not (math.isfinite(block_s) and block_s > 0):
            raise ValueError(f"block_s={block_s!r} must be a positive number of seconds")
        self.block_s = float(block_s)
        self._step = int(round(block_s * 1e9))
        self._lock = threading.Lock()
        self._reset()

    def _reset(self) -> None:
        self._t0: int | None = None
        # finished blocks, one flat typed array per column (a drain wraps each as a NumPy array at once)
        self._b = array("q")
        self._n = array("l")
        self._fmin = array("d")
        self._fmax = array("d")
        self._fsum = array("d")
        self._w = array("d")  # 6 per block
        self._pose = array("d")  # 7 per block
        self._c = array("b")
        self._cur = -1  # the block being filled (-1: none yet)
        self._cw = [0.0] * 6  # its wrench sums and last pose (written to the columns when it closes)
        self._cp: tuple[float, ...] = ()
        self._samples = 0
        self._peak = -math.inf

    def feed(self, st: ArmState) -> None:
        w = st.wrench
        if len(w) >= 6:
            w6 = (float(w[0]), float(w[1]), float(w[2]), float(w[3]), float(w[4]), float(w[5]))
        else:
            w6 = tuple(float(x) for x in w) + (math.nan,) * (6 - len(w))
        p = st.pose
        p7 = tuple(p) if len(p) == 7 else tuple(p[:7]) + (math.nan,) * (7 - len(p[:7]))
        f = math.sqrt(w6[0] * w6[0] + w6[1] * w6[1] + w6[2] * w6[2])
        fk = f if f < math.inf else math.inf  # NaN compares False: a non-finite reading is an infinite peak
        with self._lock:
            if self._samples >= MAX_SAMPLES:
                return
            if self._t0 is None:
                self._t0 = int(st.t_ns)
            b = (int(st.t_ns) - self._t0) // self._step
            self._samples += 1
            if fk > self._peak:
                self._peak = fk
            if b != self._cur:
                self._close()
                self._cur = b
                self._b.append(b)
                self._n.append(1)
                self._fmin.append(fk)
                self._fmax.append(fk)
                self._fsum.append(f)
                self._cw = list(w6)
                self._cp = p7
                self._c.append(bool(st.in_contact))
                return
            self._n[-1] += 1
            if fk < self._fmin[-1]:
                self._fmin[-1] = fk
            if fk > self._fmax[-1]:
                self._fmax[-1] = fk
            self._fsum[-1] += f
            cw = self._cw
            cw[0] += w6[0]
            cw[1] += w6[1]
            cw[2] += w6[2]
            cw[3] += w6[3]
            cw[4] += w6[4]
            cw[5] += w6[5]
            self._cp = p7
            if st.in_contact:
                self._c[-1] = 1

    def _close(self) -> None:
        """Write the block being filled into the columns (under the lock)."""
        if self._cur >= 0 and len(self._w) < 6 * len(self._b):
            self._w.extend(self._cw)
            self._pose.extend(self._cp)

    def start(self) -> None:
        """Forget the samples so far (the step begins now)."""
        with self._lock:
            self._reset()

    def drain(self, phase: HistoryPhase) -> WrenchHistory | None:
        """The samples since :meth:`start` (or the last drain) as one history message; ``None`` when none came."""
        with self._lock:
            self._close()
            t0, b, n, fmin, fmax, fsum, w, pose, c = (
                self._t0, self._b, self._n, self._fmin, self._fmax, self._fsum, self._w, self._pose, self._c,
            )
            samples, peak = self._samples, self._peak
            self._reset()
        if not b or t0 is None:
            return None
        k = len(b)
        na = np.frombuffer(n, dtype=np.dtype(f"i{n.itemsize}")).astype(np.int32)
        return WrenchHistory(
            phase=phase,
            block_s=self.block_s,
            samples=samples,
            peak_n=float(peak),
            t_s=(t0 + np.frombuffer(b, np.int64) * self._step) / 1e9,
            n=na,
            force_min=np.frombuffer(fmin, np.float64).astype(np.float32),
            force_max=np.frombuffer(fmax, np.float64).astype(np.float32),
            force_mean=(np.frombuffer(fsum, np.float64) / na).astype(np.float32),
            wrench=(np.frombuffer(w, np.float64).reshape(k, 6) / na[:, None]).astype(np.float32),
            pose=np.frombuffer(pose, np.float64).reshape(k, 7).astype(np.float32),
            in_contact=np.frombuffer(c, np.int8).astype(bool),
        )


def decimate(samples: list[ArmState], phase: HistoryPhase, block_s: float = BLOCK_S) -> WrenchHistory | None:
    """The history of ``samples`` (in time order) as :class:`WrenchRecorder` would log it."""
    r = WrenchRecorder(block_s)
    for s in samples:
        r.feed(s)
    return r.drain(phase)
