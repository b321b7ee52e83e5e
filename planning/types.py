"""Plain data types shared by registration, the prior map and the BO policies.

These are pure values (numpy arrays and strings); nothing here does I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from auscultate.logs.vocabulary import Side, Structure

#: Canonical landmark names. Body frame convention (reference models, simulated patients and the
#: MakeHuman meshes alike): metres, +x is the subject's left, +y is up, +z is the direction the subject
#: faces (out of the chest). The coronal plane is the body frame's x-y plane.
HEART_LANDMARKS: tuple[str, ...] = ("heart-aortic", "heart-pulmonic", "heart-tricuspid", "heart-mitral")
LUNG_FRONT_LANDMARKS: tuple[str, ...] = (
    "lung-front-upper-r",
    "lung-front-upper-l",
    "lung-front-lower-r",
    "lung-front-lower-l",
)
LUNG_BACK_LANDMARKS: tuple[str, ...] = (
    "lung-back-upper-r",
    "lung-back-upper-l",
    "lung-back-lower-r",
    "lung-back-lower-l",
)
NIPPLE_LANDMARKS: tuple[str, ...] = ("nipple-l", "nipple-r")
FRONT_LANDMARKS: tuple[str, ...] = HEART_LANDMARKS + LUNG_FRONT_LANDMARKS + NIPPLE_LANDMARKS
BACK_LANDMARKS: tuple[str, ...] = LUNG_BACK_LANDMARKS


def landmarks_for(structure: Structure, side: Side) -> tuple[str, ...]:
    """The auscultation landmarks searched for one structure on one side of the body."""
    if structure == "heart":
        if side != "front":
            raise ValueError("heart is auscultated on the front only")
        return HEART_LANDMARKS
    return LUNG_FRONT_LANDMARKS if side == "front" else LUNG_BACK_LANDMARKS


@dataclass(frozen=True, eq=False)
class CandidateSet:
    """Candidate stethoscope locations for one side of the body.

    ``points`` and ``normals`` are in the scan (robot base) frame; ``xy`` is each point's coronal-plane
    projection (metres, body frame x right-to-left, y up) used by the prior map and the GP.
    """

    points: np.ndarray  # (N, 3) float64
    normals: np.ndarray  # (N, 3) float64, unit, pointing out of the body
    xy: np.ndarray  # (N, 2) float64


@dataclass(frozen=True, eq=False)
class Region:
    """A region of interest: the candidate points within ``R`` of one registered landmark."""

    name: str  # equals the landmark name, e.g. "heart-mitral"
    landmark_xy: np.ndarray  # (2,) coronal position of the registered landmark
    indices: np.ndarray  # (M,) int64 indices into the CandidateSet
    structure: Structure = "heart"
    side: Side = "front"
    meta: dict[str, float] = field(default_factory=dict)
