"""What one examination has established so far: the state the skills read and change.

The graph only says which API may follow which; it does not say that a scan needs a target. Preconditions
therefore live here, next to the state they are about, and a skill whose precondition is missing fails
its step with the reason (no motion) instead of guessing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


class PreconditionError(RuntimeError):
    """A step cannot run yet: the message names the API that has to come first."""


@dataclass
class ScanTarget:
    """Where ``detect_organ`` decided to scan: a skin path in the world frame, start to end."""

    organ: str  # graph enum name, e.g. "kidney"
    organ_key: str  # anatomy instance, e.g. "kidney_right"
    path_points: np.ndarray  # (n, 3) skin points
    path_normals: np.ndarray  # (n, 3) inward unit normals (the probe axis)
    view_index: int  # the path point with the best view of the organ, where the probe rests after a sweep
    #: The skin point and normal the probe rests at now (the best view; after vessel tracking, its end).
    rest_point: np.ndarray | None = None
    rest_normal: np.ndarray | None = None
    localisation: dict[str, Any] = field(default_factory=dict)  # estimate vs truth, for reports and benches


@dataclass
class KeyFrame:
    """A frame worth keeping: the image and what it showed."""

    frame_id: str
    t: float
    image: np.ndarray
    organ_dice: float | None = None
    contact_force_n: float = 0.0


@dataclass
class ExamState:
    """Everything the skills of one plan share; a new plan starts from a fresh exam but the same robot."""

    plan_id: str = ""
    patient: dict[str, Any] | None = None  # the localiser's estimate of the body on the table
    patient_position: str | None = None
    gel_applied: bool = False
    target: ScanTarget | None = None
    depth_cm: float | None = None
    gain_db: float | None = None
    breath_hold_until: float | None = None  # sim time
    scanned: bool = False
    frozen: KeyFrame | None = None
    frozen_frame: Any = None  # the UltrasoundFrame behind ``frozen`` (geometry and truth for measuring)
    key_frames: list[KeyFrame] = field(default_factory=list)
    segmentation: dict[str, Any] | None = None
    measurements: dict[str, float] = field(default_factory=dict)
    doppler: dict[str, Any] | None = None
    doppler_image: np.ndarray | None = None
    saved_frame_ids: list[str] = field(default_factory=list)
    #: (t, measured force along the probe axis, set-point) while the probe was in contact.
    force_log: list[tuple[float, float, float]] = field(default_factory=list)
    reports: list[str] = field(default_factory=list)

    def require(self, condition: object, missing: str) -> None:
        if not condition:
            raise PreconditionError(missing)
