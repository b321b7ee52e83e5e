"""An audio-class digital stethoscope over ``sounddevice`` (PortAudio) (``pip install 'auscultate[audio]'``).

``connect`` finds the input device by index or by a case-insensitive part of its name (none, or more
than one, is a one-line error listing the inputs), takes its native sample rate (or the cell file's
``native_rate``), checks that PortAudio accepts it and waits for one block of audio (a device that
opens but never delivers fails here, not in the exam). ``record`` opens an input stream at the native rate,
collects the callback's blocks for the request's length, mixes the channels to mono and resamples to the
protocol's rate with a polyphase filter (``scipy.signal.resample_poly``). An input overflow (samples lost)
is ``DeviceFault(kind="malformed")`` (the exam records again once, as for a reply it cannot decode); no
block for 0.5 s (the device unplugged; 3 s for a stream's first block) is :class:`DeviceLost`, never a
hang. Silence and clipping are not
refused here: the recording is returned and the estimators flag them, as for the simulated stethoscope.

:class:`LoopbackStethoscope` (cell driver ``audio-loopback``) checks that path without a stethoscope: it
plays the simulated stethoscope's sound into a PulseAudio null sink (``paplay``) and records the sink's
monitor through :class:`AudioStethoscope`.

Tested through a real sound server (PulseAudio, a null sink's monitor) on a machine with no sound card;
never with a stethoscope.
"""

from __future__ import annotations

import math
import queue
from typing import Any

import numpy as np

from auscultate.adapters.cellfile import AudioSpec, require
from auscultate.adapters.contracts import (
    Clock,
    DeviceFault,
    DeviceLost,
    DeviceNotConnected,
    Stethoscope,
    WallClock,
)
from auscultate.logs.messages import Audio, RecordRequest

__all__ = ["AudioStethoscope", "LoopbackStethoscope", "find_input"]

MAX_RECORD_S = 60.0
BLOCK_S = 0.05
#: no block for this long during a recording is a lost device (blocks come every 0.05 s)
LOST_AFTER_S = 0.5
#: the first block of a stream may take longer (measured: 0.8 s through PulseAudio after PortAudio starts)
START_TIMEOUT_S = 3.0


def find_input(sd: Any, device: str | int) -> int:
    """The PortAudio index of the input device ``device`` (an index, or part of a name)."""
    devs = list(sd.query_devices())
    inputs = [(i, d["name"]) for i, d in enumerate(devs) if d["max_input_channels"] > 0]
    if not inputs:  # PortAudio lists only the inputs this user may open
        raise DeviceNotConnected(
            "stethoscope", f"no audio input device at all (looking for {device!r}): check that it is plugged in "
            "and that this user may use it (the audio group; a sound server that lets this user in)"
        )
    listing = "; ".join(f"{i}: {n}" for i, n in inputs)
    if isinstance(device, int):
        if device not in [i for i, _ in inputs]:
            raise DeviceNotConnected("stethoscope", f"no audio input device {device}; inputs: {listing}")
        return device
    hits = [(i, n) for i, n in inputs if device.lower() in n.lower()]
    exact = [(i, n) for i, n in hits if n.lower() == device.lower()]
    if len(exact) == 1:
        return exact[0][0]
    if not hits:
        raise DeviceNotConnected("stethoscope", f"no audio input device named like {device!r}; inputs: {listing}")
    if len(hits) > 1:
        raise DeviceNotConnected(
            "stethoscope", f"{device!r} names {len(hits)} inputs ({'; '.join(f'{i}: {n}' for i, n in hits)}); "
            "give more of the name or the index"
        )
    return hits[0][0]


class AudioStethoscope(Stethoscope):
    """A stethoscope that is an audio input (see the module docstring)."""

    def __init__(
        self,
        device: str | int,
        *,
        sample_rate: int = 4000,
        native_rate: int = 0,
        channels: int = 1,
        clock: Clock | None = None,
    ) -> None:
        self.device = device
        self.sample_rate = int(sample_rate)
        self.native_rate = int(native_rate)
        self.channels = int(channels)
        self.clock = clock if clock is not None else WallClock()
        self._index: int | None = None
        self._name = ""
        self.overflows = 0

    @classmethod
    def from_spec(cls, spec: AudioSpec, *, clock: Clock | None = None) -> AudioStethoscope:
        require("audio")
        return cls(spec.device, sample_rate=spec.sample_rate, native_rate=spec.native_rate,
                   channels=spec.channels, clock=clock)

    @property
    def device_id(self) -> str:
        return f"audio-{self._name or self.device}@{self.native_rate or '?'}Hz"

    @property
    def identity(self) -> dict[str, str]:
        """Driver, SDK (sounddevice and PortAudio versions) and the input device (name, index, rate)."""
        out = {"driver": "audio", "device": str(self.device), "name": self._name,
               "index": "" if self._index is None else str(self._index), "native_rate": str(self.native_rate)}
        sd = getattr(self, "_sd", None)
        if sd is not None:
            out["sdk"] = f"sounddevice {getattr(sd, '__version__', '?')}, {sd.get_portaudio_version()[1]}"
        return out

    def connect(self) -> None:
        sd = require("audio")
        self._sd = sd
        if hasattr(sd, "_terminate") and hasattr(sd, "_initialize"):
            sd._terminate()  # PortAudio lists devices once, at start: list them again (a device plugged in
            sd._initialize()  # since, the sound server's environment), as sounddevice's documentation advises
        try:
            idx = find_input(sd, self.device)
            info = sd.query_devices(idx)
            rate = self.native_rate or int(round(info["default_samplerate"]))
            sd.check_input_settings(device=idx, samplerate=rate, channels=self.channels, dtype="float32")
        except sd.PortAudioError as e:
            raise DeviceNotConnected(
                "stethoscope", f"cannot open audio input {self.device!r} ({e}); check the device and that this "
                "user may use it (the audio group)"
            ) from None
        self._index, self._name, self.native_rate = idx, str(info["name"]), rate
        try:
            self._probe()
        except DeviceNotConnected:
            self._index = None
            raise

    def record(self, req: RecordRequest) -> Audio:
        sec = req.seconds
        if isinstance(sec, bool) or not isinstance(sec, (int, float)) or not math.isfinite(sec) or not 0.05 <= sec <= MAX_RECORD_S:
            raise DeviceFault("stethoscope", f"seconds={sec!r} must be in [0.05, {MAX_RECORD_S:.0f}]", kind="invalid_request")
        if req.structure not in ("heart", "lung"):
            raise DeviceFault("stethoscope", f"structure={req.structure!r} must be 'heart' or 'lung'", kind="invalid_request")
        if self._index is None:
            raise DeviceNotConnected("stethoscope", "not connected")
        sd = self._sd
        need = int(math.ceil(sec * self.native_rate))
        blocks: queue.Queue[np.ndarray] = queue.Queue()
        lost: list[str] = []

        def callback(indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
            if status.input_overflow:
                lost.append("input overflow")
            blocks.put(indata.copy())

        got: list[np.ndarray] = []
        n = 0
        stream: Any = None
        try:
            stream = sd.InputStream(device=self._index, samplerate=self.native_rate, channels=self.channels,
                                    dtype="float32", blocksize=int(self.native_rate * BLOCK_S), callback=callback)
            stream.start()
            while n < need:
                wait = LOST_AFTER_S if got else START_TIMEOUT_S
                try:
                    b = blocks.get(timeout=wait)
                except queue.Empty:
                    raise DeviceLost(
                        "stethoscope", f"no audio from {self._name} for {wait:g} s; is it still plugged in?"
                    ) from None
                got.append(b)
                n += len(b)
        except sd.PortAudioError as e:
            raise DeviceLost("stethoscope", f"the audio input {self._name} failed: {e}") from None
        finally:
            if stream is not None:
                self._close(stream, drain=n >= need)
        if lost:
            self.overflows += 1
            raise DeviceFault("stethoscope", f"{lost[0]}: samples were lost; recording again", kind="malformed")
        x = np.concatenate(got, axis=0)[:need].astype(np.float64).mean(axis=1)
        y = self._resample(x)
        out = int(round(sec * self.sample_rate))
        y = np.pad(y, (0, max(0, out - len(y))))[:out]
        self.clock.advance(float(sec))  # a simulated clock: the recording's length; a real one: no-op
        return Audio(samples=np.clip(y, -1.0, 1.0).astype(np.float32), sample_rate=self.sample_rate,
                     device_id=self.device_id, structure=req.structure)

    def _close(self, stream: Any, drain: bool) -> None:
        """Stop (a finished recording) or abort (a lost device: do not wait for buffers that never come)."""
        try:
            stream.stop() if drain else stream.abort()
        except self._sd.PortAudioError:
            pass
        finally:
            try:
                stream.close(ignore_errors=True)
            except self._sd.PortAudioError:
                pass

    def _probe(self) -> None:
        """Open the input once and wait for its first block: a device that opens but gives no audio (no
        permission, a sound server that never delivers) fails at connect, not in the first recording."""
        sd = self._sd
        first: queue.Queue[int] = queue.Queue()
        stream: Any = None
        try:
            stream = sd.InputStream(device=self._index, samplerate=self.native_rate, channels=self.channels,
                                    dtype="float32", blocksize=int(self.native_rate * BLOCK_S),
                                    callback=lambda indata, frames, t, status: first.put(frames))
            stream.start()
            first.get(timeout=START_TIMEOUT_S)
        except queue.Empty:
            raise DeviceNotConnected(
                "stethoscope", f"the audio input {self._name} opened but gave no audio within {START_TIMEOUT_S:g} s; "
                "check the device and that this user may use it (the audio group)"
            ) from None
        except sd.PortAudioError as e:
            raise DeviceNotConnected(
                "stethoscope", f"cannot record from the audio input {self._name} ({e}); check the device and "
                "that this user may use it (the audio group)"
            ) from None
        finally:
            if stream is not None:
                self._close(stream, drain=False)

    def _resample(self, x: np.ndarray) -> np.ndarray:
        if self.native_rate == self.sample_rate:
            return x
        from scipy.signal import resample_poly

        g = math.gcd(self.native_rate, self.sample_rate)
        return resample_poly(x, self.sample_rate // g, self.native_rate // g)


class LoopbackStethoscope(Stethoscope):
    """The simulated chest sound through a real sound server (cell driver ``audio-loopback``).

    ``record`` asks ``sim`` (the simulated stethoscope, at the patient's contact) for the sound of the
    request, plays it on a loop for ``seconds + LEAD_S + TAIL_S`` into the PulseAudio null sink ``sink``
    with ``paplay``, waits
    ``LEAD_S`` and records ``seconds`` of the sink's monitor through PortAudio (the ALSA ``pulse`` device,
    the monitor made its default source with ``PULSE_SOURCE``), with :class:`AudioStethoscope`'s code:
    native rate, resampling, overflow and lost-device checks. ``connect`` loads the null sink into the
    running PulseAudio server if it is not there (and unloads it at ``disconnect``). ``last_played`` is the
    sound played (for tests). Simulated time advances by ``seconds`` (the simulated stethoscope's).
    """

    LEAD_S = 0.5
    #: after the sink starts playing, a new recording's first block comes ~1.5 s late (measured through
    #: PulseAudio 16; the audio of that time is not delivered): the sound covers it
    TAIL_S = 2.5

    def __init__(self, sim: Stethoscope, *, sink: str = "auscultate_loopback", sample_rate: int = 4000) -> None:
        self.sim = sim
        self.sink = sink
        self.sample_rate = int(sample_rate)
        self._rec: AudioStethoscope | None = None
        self._module: str | None = None
        self.last_played: np.ndarray | None = None

    @classmethod
    def from_spec(cls, spec: AudioSpec, sim: Stethoscope) -> LoopbackStethoscope:
        require("audio")
        return cls(sim, sink=spec.sink, sample_rate=spec.sample_rate)

    @property
    def device_id(self) -> str:
        inner = self._rec.device_id if self._rec is not None else "pulse"
        return f"loopback-{self.sink}:{inner}"

    @property
    def identity(self) -> dict[str, str]:
        inner = self._rec.identity if self._rec is not None else {}
        return {**inner, "driver": "audio-loopback", "sink": self.sink, "plays": self.sim.device_id}

    def _pactl(self, *args: str) -> str:
        import subprocess

        try:
            r = subprocess.run(["pactl", *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise DeviceNotConnected("stethoscope", f"pactl {args[0]} failed ({e}); install pulseaudio-utils") from None
        if r.returncode != 0:
            raise DeviceNotConnected(
                "stethoscope", f"no PulseAudio server to loop the sound through (pactl: "
                f"{(r.stderr or r.stdout).strip().splitlines()[-1] if (r.stderr or r.stdout).strip() else r.returncode}); "
                "start one with: pulseaudio --start"
            )
        return r.stdout

    def connect(self) -> None:
        import os
        import shutil

        if self._rec is not None:
            return
        for exe, pkg in (("pactl", "pulseaudio-utils"), ("paplay", "pulseaudio-utils")):
            if shutil.which(exe) is None:
                raise DeviceNotConnected("stethoscope", f"{exe} is not installed (Debian: {pkg})")
        self.sim.connect()
        sinks = [ln.split("\t")[1] for ln in self._pactl("list", "short", "sinks").splitlines() if "\t" in ln]
        if self.sink not in sinks:
            self._module = self._pactl("load-module", "module-null-sink", f"sink_name={self.sink}").strip()
        os.environ["PULSE_SOURCE"] = f"{self.sink}.monitor"  # what the ALSA 'pulse' device records
        rec = AudioStethoscope("pulse", sample_rate=self.sample_rate)
        rec.connect()
        self._rec = rec

    def disconnect(self) -> None:
        self._rec = None
        if self._module is not None:
            module, self._module = self._module, None
            try:
                self._pactl("unload-module", module)
            except DeviceNotConnected:
                pass  # the server is gone, and the sink with it
        self.sim.disconnect()

    def record(self, req: RecordRequest) -> Audio:
        import subprocess
        import tempfile
        import time

        sec = req.seconds
        if isinstance(sec, bool) or not isinstance(sec, (int, float)) or not math.isfinite(sec) or not 0.05 <= sec <= MAX_RECORD_S:
            raise DeviceFault("stethoscope", f"seconds={sec!r} must be in [0.05, {MAX_RECORD_S:.0f}]", kind="invalid_request")
        if self._rec is None:
            raise DeviceNotConnected("stethoscope", "not connected")
        import soundfile as sf

        played = self.sim.record(req)  # the simulated sound (and simulated time) of exactly this recording
        x = np.asarray(played.samples, dtype=np.float32)
        reps = int(math.ceil((float(sec) + self.LEAD_S + self.TAIL_S) / float(sec)))
        self.last_played = np.tile(x, reps)  # played on a loop: the recording is a window of it
        with tempfile.TemporaryDirectory(prefix="auscultate-loopback-") as tmp:
            wav = f"{tmp}/played.wav"
            sf.write(wav, self.last_played, played.sample_rate, subtype="FLOAT")
            try:
                player = subprocess.Popen(["paplay", f"--device={self.sink}", "--latency-msec=50", wav],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            except OSError as e:
                raise DeviceLost("stethoscope", f"cannot play into {self.sink}: {e}") from None
            try:
                time.sleep(self.LEAD_S)
                if player.poll() not in (None, 0):
                    err = (player.stderr.read().decode(errors="replace").strip() if player.stderr else "")
                    raise DeviceLost("stethoscope", f"paplay into {self.sink} failed: {err or player.returncode}")
                a = self._rec.record(req)
            finally:
                if player.poll() is None:
                    player.terminate()
                player.wait(timeout=5)
                if player.stderr is not None:
                    player.stderr.close()
        return Audio(samples=a.samples, sample_rate=a.sample_rate, device_id=self.device_id, structure=req.structure)
