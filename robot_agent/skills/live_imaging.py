"""The live ultrasound stream: frames formed from the probe's pose while the arm moves.

The motion loops call :meth:`LiveImaging.on_frame` at ~10 Hz of simulated time. Each call forms a B-mode
frame from the probe's actual pose, contact and pressing force (so the picture degrades when contact is
poor, and is black off the skin), keeps it as the live frame, streams it as JPEG, and, during a sweep,
scores how much of the target organ it shows, so the scan can come back to the best view.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot_agent.daemon.protocol import FrameSink
from robot_agent.perception.segmentation import segment_frame
from robot_agent.sim.ultrasound import UltrasoundFrame, UltrasoundSimulator, encode_jpeg
from robot_agent.sim.world import SimWorld

#: Used before ``set_imaging`` when no target organ suggests a depth either.
FALLBACK_DEPTH_CM = 12.0
FALLBACK_GAIN_DB = 50.0


@dataclass
class ViewScore:
    """How well one frame of a sweep showed the target: segmented area (mm^2) at that probe position."""

    t: float
    area_mm2: float
    tcp_position: np.ndarray


@dataclass
class LiveImaging:
    simulator: UltrasoundSimulator
    #: () -> the pressing force along the probe axis (N), as the force controller measures it.
    force_n: Callable[[], float]
    sink: FrameSink | None = None
    jpeg_quality: int = 80
    depth_cm: float | None = None
    gain_db: float = FALLBACK_GAIN_DB
    #: While set (organ graph name, expected depth mm), every frame is segmented and scored.
    tracking: tuple[str, float | None] | None = None
    latest: UltrasoundFrame | None = None
    latest_id: str | None = None
    latest_t: float = 0.0
    views: list[ViewScore] = field(default_factory=list)
    frame_prefix: str = "us"
    count: int = 0

    def start_exam(self, plan_id: str) -> None:
        self.frame_prefix = f"{plan_id}-us"
        self.latest, self.latest_id, self.views, self.tracking = None, None, [], None

    def capture(self, world: SimWorld) -> UltrasoundFrame:
        """Form the frame the probe sees now (also what on_frame streams)."""
        p, R = world.tcp_pose()
        frame = self.simulator.frame(
            world.world_to_patient(p), R, probe=world.mounted_probe,
            depth_cm=self.depth_cm or FALLBACK_DEPTH_CM, gain_db=self.gain_db,
            force_n=max(0.0, float(self.force_n())), contact=world.in_contact())
        self.count += 1
        self.latest, self.latest_t = frame, world.time
        self.latest_id = f"{self.frame_prefix}-{self.count:05d}"
        return frame

    def on_frame(self, world: SimWorld, t: float) -> None:
        frame = self.capture(world)
        if self.sink is not None and self.latest_id is not None:
            h, w = frame.image.shape[:2]
            self.sink.publish_frame(frame_id=self.latest_id, source="ultrasound", t=t, encoding="jpeg",
                                    width=w, height=h, data=encode_jpeg(frame.image, self.jpeg_quality))
        if self.tracking is not None and frame.contact:
            organ, depth_mm = self.tracking
            seg = segment_frame(frame, organ, expected_depth_mm=depth_mm)
            area = float(seg.mask.sum()) * frame.spacing_mm**2 if seg.found else 0.0
            self.views.append(ViewScore(t, area, world.tcp_pose()[0].copy()))
