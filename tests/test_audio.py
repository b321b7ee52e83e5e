"""AudioStethoscope through a real sound server: a known tone played into a PulseAudio null sink
(``paplay``) is recorded from the sink's monitor through PortAudio (``sounddevice``), resampled to the
protocol's rate; its frequency and level must be the tone's. Skipped, with the reason, where PulseAudio,
paplay or PortAudio are missing (Debian: pulseaudio pulseaudio-utils libportaudio2)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from auscultate.adapters.contracts import DeviceLost, DeviceNotConnected, Devices, SimClock
from auscultate.logs.messages import RecordRequest
from tests.contract_suite import Cell, StethoscopeContract

SINK = "auscultate_test_sink"
TONE_HZ, TONE_AMP = 180.0, 0.4


def _need() -> None:
    for exe in ("pulseaudio", "paplay"):
        if shutil.which(exe) is None:
            pytest.skip(f"{exe} is not installed (Debian: pulseaudio pulseaudio-utils)")
    try:
        import sounddevice  # noqa: F401
    except (ImportError, OSError) as e:
        pytest.skip(f"sounddevice/PortAudio unusable ({e}); pip install 'auscultate[audio]', Debian libportaudio2")


def _start_server(run: Path) -> int:
    run.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PULSE_RUNTIME_PATH": str(run)}
    r = subprocess.run(
        ["pulseaudio", "--daemonize=yes", "--exit-idle-time=-1", "-n", "--load=module-native-protocol-unix",
         f"--load=module-null-sink sink_name={SINK}"], env=env, capture_output=True, text=True, timeout=20)
    for _ in range(50):
        if (run / "pid").exists():
            return int((run / "pid").read_text().split()[0])
        time.sleep(0.1)
    pytest.skip(f"pulseaudio did not start: {r.stderr.strip()[-300:]}")


@contextlib.contextmanager
def _served(run: Path, kill_with: int) -> Iterator[int]:
    """A PulseAudio server in ``run`` that this process records from (its pid); killed with ``kill_with`` after."""
    pid = _start_server(run)  # (the driver lists the devices again at connect: this server's 'pulse' device)
    old = {k: os.environ.get(k) for k in ("PULSE_RUNTIME_PATH", "PULSE_SOURCE")}
    os.environ["PULSE_RUNTIME_PATH"] = str(run)
    os.environ["PULSE_SOURCE"] = f"{SINK}.monitor"  # what the ALSA 'pulse' device records
    try:
        yield pid
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        try:
            os.kill(pid, kill_with)
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def pulse(tmp_path_factory) -> Iterator[Path]:
    _need()
    run = tmp_path_factory.mktemp("pulse")
    with _served(run, 15):
        yield run


def _tone(path: Path, seconds: float = 4.0, rate: int = 44100) -> Path:
    import soundfile as sf

    t = np.arange(int(seconds * rate)) / rate
    sf.write(path, (TONE_AMP * np.sin(2 * np.pi * TONE_HZ * t)).astype(np.float32), rate, subtype="FLOAT")
    return path


def _play(run: Path, wav: Path) -> subprocess.Popen:
    p = subprocess.Popen(["paplay", f"--device={SINK}", str(wav)], env={**os.environ, "PULSE_RUNTIME_PATH": str(run)})
    time.sleep(0.4)  # the stream is up and the tone is in the monitor
    return p


def _steth(clock=None):
    from auscultate.adapters.audio import AudioStethoscope

    s = AudioStethoscope("pulse", sample_rate=4000, clock=clock or SimClock())
    s.connect()
    return s


def test_a_tone_played_into_the_sink_is_recorded_at_its_frequency_and_level(pulse, tmp_path):
    steth = _steth()
    assert steth.native_rate == 44100  # the sound server's rate, resampled to the protocol's 4 kHz
    player = _play(pulse, _tone(tmp_path / "tone.wav"))
    try:
        a = steth.record(RecordRequest(seconds=1.5, structure="heart"))
    finally:
        player.wait(timeout=10)
    assert a.sample_rate == 4000 and a.samples.size == 6000 and a.samples.dtype == np.float32
    x = a.samples.astype(np.float64)[1000:]  # past the stream's start
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), n=1 << 16))
    f = np.fft.rfftfreq(1 << 16, 1 / 4000)[int(np.argmax(spec))]
    assert abs(f - TONE_HZ) < 1.0, f
    rms = float(np.sqrt(np.mean(x**2)))
    assert abs(rms - TONE_AMP / np.sqrt(2)) < 0.1 * TONE_AMP, rms
    assert "pulse" in a.device_id and "44100" in a.device_id


def test_silence_when_nothing_plays(pulse):
    a = _steth().record(RecordRequest(seconds=0.5, structure="lung"))
    assert float(np.max(np.abs(a.samples))) < 1e-3 and a.samples.size == 2000


def test_an_unknown_device_is_one_line_listing_the_inputs(pulse):
    from auscultate.adapters.audio import AudioStethoscope

    with pytest.raises(DeviceNotConnected) as ei:
        AudioStethoscope("Littmann 3200").connect()
    msg = str(ei.value)
    assert "no audio input device named like 'Littmann 3200'" in msg and "pulse" in msg and "\n" not in msg


def test_the_server_going_away_mid_recording_is_device_lost_within_a_second(tmp_path):
    _need()
    with _served(tmp_path / "pulse-lost", 9) as pid:
        steth = _steth()
        import threading

        killed: list[float] = []

        def kill() -> None:
            os.kill(pid, 9)
            killed.append(time.monotonic())

        threading.Timer(2.0, kill).start()  # mid-recording (after connect's probe the first block comes at once)
        with pytest.raises(DeviceLost, match="no audio from pulse for 0.5 s"):
            steth.record(RecordRequest(seconds=5.0, structure="heart"))
        assert killed and time.monotonic() - killed[0] < 1.0


class TestAudioStethoscopeContract(StethoscopeContract):
    @pytest.fixture
    def cell(self, pulse) -> Iterator[Cell]:
        clock = SimClock()
        yield Cell(devices=Devices(arm=None, camera=None, stethoscope=_steth(clock), operator=None),  # type: ignore[arg-type]
                   clock=clock)


def test_served_over_zenoh_from_a_cell_file_with_the_simulated_arm(pulse, tmp_path):
    """``devices --cell-file`` naming only the stethoscope: the real driver over Zenoh, the arm simulated."""
    import select
    import sys

    from auscultate.adapters.factory import make_devices
    from auscultate.logs.messages import HomeRequest
    from tests.test_contract_zenoh import free_port

    cell = tmp_path / "cell.toml"
    cell.write_text('[cell]\nname = "audiotest"\n\n[stethoscope]\ndriver = "audio"\ndevice = "pulse"\nsample_rate = 4000\n')
    ep = f"tcp/127.0.0.1:{free_port()}"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "auscultate.adapters.zenoh.cli", "--cell-file", str(cell),
                             "--listen", ep, "--serve-seconds", "60"], cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = ""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not line.startswith("READY"):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            if select.select([proc.stdout], [], [], 0.2)[0]:
                line = proc.stdout.readline()
        assert "cell=audiotest" in line and "real=stethoscope" in line and "audio-pulse@44100Hz" in line, line
        devices, _ = make_devices("zenoh", seed=0, clock=SimClock(), connect=ep, cell="audiotest")
        devices.connect()
        try:
            assert devices.arm.home(HomeRequest(v_max=0.065, w_max=1.0)).ok  # the simulated arm
            player = _play(pulse, _tone(tmp_path / "tone.wav"))
            a = devices.stethoscope.record(RecordRequest(seconds=1.5, structure="heart"))
            player.wait(timeout=10)
        finally:
            devices.disconnect()
        x = a.samples.astype(np.float64)[1000:]
        f = np.fft.rfftfreq(1 << 16, 1 / 4000)[int(np.argmax(np.abs(np.fft.rfft(x * np.hanning(len(x)), n=1 << 16))))]
        assert a.sample_rate == 4000 and abs(f - TONE_HZ) < 1.0
    finally:
        proc.terminate()
        proc.wait(timeout=15)


# ------------------------------------------------------------------ audio-loopback (the simulated sound)
def _loopback(sink: str = SINK, seconds_world: int = 0, clock: SimClock | None = None):
    """The ``audio-loopback`` driver over a simulated stethoscope held on the patient's heart (7 N)."""
    from auscultate.adapters.audio import LoopbackStethoscope
    from auscultate.adapters.sim.stethoscope import SimStethoscope
    from auscultate.adapters.sim.world import SimWorld

    w = SimWorld.generate(seconds_world, clock if clock is not None else SimClock())
    name = w.patient.landmark_names("heart", "front")[0]
    t = w.world_from_body
    w.in_contact, w.force_n = True, 7.0
    w.contact_point = t[:3, :3] @ w.patient.body.landmarks[name] + t[:3, 3]
    steth = LoopbackStethoscope(SimStethoscope(w, sample_rate=4000), sink=sink, sample_rate=4000)
    steth.connect()
    return steth


def _overlap_ncc(played: np.ndarray, rec: np.ndarray) -> tuple[float, int]:
    """The normalised cross-correlation of ``rec`` with ``played`` over their overlap at the best lag."""
    from scipy.signal import correlate

    c = correlate(played.astype(np.float64), rec.astype(np.float64), mode="full")
    lag = int(np.argmax(c)) - (len(rec) - 1)  # rec[k] ~ played[k + lag]
    lo, hi = max(0, -lag), min(len(rec), len(played) - lag)
    a, b = played[lo + lag:hi + lag].astype(np.float64), rec[lo:hi].astype(np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))), lag


def test_loopback_records_what_it_played(pulse, monkeypatch):
    monkeypatch.setenv("PULSE_SOURCE", os.environ["PULSE_SOURCE"])  # the driver sets it; restore it after
    steth = _loopback()
    try:
        a = steth.record(RecordRequest(seconds=2.0, structure="heart"))
    finally:
        steth.disconnect()
    played = steth.last_played
    assert played is not None and played.size >= int((2.0 + steth.LEAD_S + steth.TAIL_S) * 4000)
    assert a.sample_rate == 4000 and a.samples.size == 8000 and a.samples.dtype == np.float32
    assert a.device_id == f"loopback-{SINK}:audio-pulse@44100Hz"
    ncc, lag = _overlap_ncc(played, a.samples)
    # the recording is a window of what was played: 4 kHz -> PulseAudio (44.1 kHz) -> PortAudio -> 4 kHz
    assert ncc >= 0.95, (ncc, lag)
    assert 0.0 <= lag / 4000 <= steth.LEAD_S + steth.TAIL_S, lag
    seg = played[lag:lag + a.samples.size].astype(np.float64)
    ratio = float(np.std(a.samples) / np.std(seg))
    assert 0.8 < ratio < 1.25, ratio  # the null sink at 100 %: the same level


def test_loopback_loads_its_sink_and_a_server_gone_mid_recording_is_device_lost_within_a_second(tmp_path, monkeypatch):
    """The sound server killed while the loopback records. (Unloading the sink instead is not a lost device
    through PulseAudio 16: the server moves the recording to another source, measured; it goes on, silent.)"""
    import threading

    from auscultate.adapters.audio import LoopbackStethoscope

    _need()
    run = tmp_path / "pulse-loop-lost"
    pid = _start_server(run)
    monkeypatch.setenv("PULSE_RUNTIME_PATH", str(run))
    monkeypatch.setenv("PULSE_SOURCE", f"{SINK}.monitor")
    try:
        steth = _loopback(sink="auscultate_gone")  # not there: connect loads it
        assert steth._module is not None
        gone: list[float] = []

        def unplug() -> None:  # once the recording is under way (the sound is synthesized first)
            while steth.last_played is None:
                time.sleep(0.01)
            time.sleep(LoopbackStethoscope.LEAD_S + 3.5)  # blocks are coming: the first is due within 3 s
            os.kill(pid, 9)
            gone.append(time.monotonic())

        threading.Thread(target=unplug, daemon=True).start()
        with pytest.raises(DeviceLost) as ei:
            steth.record(RecordRequest(seconds=8.0, structure="heart"))
        assert gone, "the recording ended before the server was killed"
        waited = time.monotonic() - gone[0]
        assert waited < 1.0, waited
        assert "\n" not in str(ei.value)
        steth.disconnect()  # the sink went with the server: nothing to unload, no error
    finally:
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass


def test_loopback_without_a_sound_server_is_one_line(tmp_path, monkeypatch):
    _need()
    from auscultate.adapters.audio import LoopbackStethoscope
    from auscultate.adapters.sim.stethoscope import SimStethoscope
    from auscultate.adapters.sim.world import SimWorld

    monkeypatch.setenv("PULSE_RUNTIME_PATH", str(tmp_path / "no-server"))
    monkeypatch.setenv("PULSE_SERVER", f"unix:{tmp_path / 'no-server' / 'native'}")
    steth = LoopbackStethoscope(SimStethoscope(SimWorld.generate(0, SimClock())))
    with pytest.raises(DeviceNotConnected) as ei:
        steth.connect()
    msg = str(ei.value)
    assert "no PulseAudio server" in msg and "pulseaudio --start" in msg and "\n" not in msg, msg


class TestLoopbackStethoscopeContract(StethoscopeContract):
    """The contract suite's stethoscope part against ``audio-loopback`` (simulated time: the request's)."""

    @pytest.fixture
    def cell(self, pulse, monkeypatch) -> Iterator[Cell]:
        monkeypatch.setenv("PULSE_SOURCE", os.environ["PULSE_SOURCE"])
        clock = SimClock()
        steth = _loopback(clock=clock)
        yield Cell(devices=Devices(arm=None, camera=None, stethoscope=steth, operator=None),  # type: ignore[arg-type]
                   clock=clock)
        steth.disconnect()
