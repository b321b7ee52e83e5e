"""The simulated digital stethoscope: what the chest piece hears at the current contact.

``record(RecordRequest(seconds, structure))`` synthesizes ``seconds`` of audio at ``sample_rate`` with
:func:`auscultate.adapters.sim.sound.synthesize`: with contact, the quality is the patient's true quality field at
the contact point (:meth:`auscultate.adapters.sim.patient.Patient.true_quality`) and the force is the current
contact force; off the patient, ``contact=False`` (ambient and rub only). The patient's heart rate,
respiratory rate and murmur are passed through. With ``clean_sources`` (a folder of WAV files,
``<folder>/heart/*.wav`` and ``<folder>/lung/*.wav`` or a flat folder), a real clean recording picked by
the device's seeded generator replaces the synthetic target. The clock advances by ``seconds``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from auscultate.adapters.contracts import DeviceFault, DeviceNotConnected, Stethoscope
from auscultate.adapters.sim.world import SimWorld
from auscultate.logs.messages import Audio, RecordRequest
from auscultate.logs.vocabulary import STRUCTURES, Structure

__all__ = ["MAX_RECORD_S", "SimStethoscope"]

MAX_RECORD_S = 120.0


class SimStethoscope(Stethoscope):
    """Stethoscope of a :class:`SimWorld`."""

    def __init__(
        self,
        world: SimWorld,
        sample_rate: int = 4000,
        clean_sources: Path | None = None,
        device_id: str = "sim-stethoscope",
    ) -> None:
        if (
            isinstance(sample_rate, bool)
            or not isinstance(sample_rate, int)
            or not 1000 <= sample_rate <= 48000
        ):
            raise ValueError(f"sample_rate={sample_rate!r} must be an integer in 1000..48000 Hz")
        self.world = world
        self.sample_rate = sample_rate
        self.clean_sources = Path(clean_sources) if clean_sources is not None else None
        self._sources: dict[str, list[tuple[np.ndarray, int]]] = {}
        self._device_id = device_id
        self._rng = world.rngs["stethoscope"]

    @property
    def device_id(self) -> str:
        return self._device_id

    def connect(self) -> None:
        """Load the clean sources now: a missing or empty folder fails early with DeviceNotConnected."""
        if self.clean_sources is not None:
            from auscultate.adapters.sim.sound import SoundSynthesisError

            for s in STRUCTURES:
                try:
                    self._load(s)
                except SoundSynthesisError as e:
                    raise DeviceNotConnected("stethoscope", str(e)) from None

    def _load(self, structure: Structure) -> list[tuple[np.ndarray, int]]:
        from auscultate.adapters.sim.sound import load_clean_sources

        if structure not in self._sources:
            assert self.clean_sources is not None
            self._sources[structure] = load_clean_sources(self.clean_sources, structure)
        return self._sources[structure]

    def record(self, req: RecordRequest) -> Audio:
        from auscultate.adapters.sim.sound import SoundSynthesisError, synthesize

        sec = req.seconds
        if (
            isinstance(sec, bool)
            or not isinstance(sec, (int, float))
            or not math.isfinite(sec)
            or not 0.05 <= sec <= MAX_RECORD_S
        ):
            raise DeviceFault(
                "stethoscope",
                f"seconds={sec!r} must be in [0.05, {MAX_RECORD_S:.0f}]",
                kind="invalid_request",
            )
        if req.structure not in ("heart", "lung"):
            raise DeviceFault(
                "stethoscope",
                f"structure={req.structure!r} must be 'heart' or 'lung'",
                kind="invalid_request",
            )
        w = self.world
        p = w.patient
        source = rate = None
        if self.clean_sources is not None:
            try:
                srcs = self._load(req.structure)
            except SoundSynthesisError as e:
                raise DeviceFault("stethoscope", str(e), kind="no_sources") from None
            source, rate = srcs[int(self._rng.integers(len(srcs)))]
        contact = w.in_contact
        quality = w.quality_at_contact(req.structure) if contact else 0.0
        force_n = float(w.force_n) if contact else 0.0
        # the arm holds the stethoscope meanwhile (its state stream goes on); an arm with dynamics returns
        # the contact force over the recording, which the sound then follows
        trace = w.hold(float(sec))
        try:
            x = synthesize(
                req.structure,
                float(quality),
                float(sec),
                self.sample_rate,
                self._rng,
                force_n=force_n,
                force_trace=trace if contact else None,
                contact=bool(contact),
                heart_rate_bpm=p.heart_rate_bpm,
                resp_rate_bpm=p.resp_rate_bpm,
                murmur=p.murmur,
                source=source,
                source_rate=rate,
            )
        except SoundSynthesisError as e:
            raise DeviceFault("stethoscope", str(e), kind="synthesis") from None
        return Audio(
            samples=x, sample_rate=self.sample_rate, device_id=self._device_id, structure=req.structure
        )
