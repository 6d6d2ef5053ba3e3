"""The robot agent's one typed settings object (DESIGN invariant 4).

Environment variables with prefix ``USPILOT_AGENT_`` and nested delimiter ``__`` set any field, e.g.
``USPILOT_AGENT_DAEMON__REDIS_URL=redis://robot-redis:6379/0`` or
``USPILOT_AGENT_ADMITTANCE__DEFAULT_SETPOINT_N=4``. Each part's model lives next to the code it tunes;
this object only composes them, so there is one place to read a deployment's configuration.

The safety limits are here because a robot cell's commissioning sets them, but nothing that arrives on a
stream or in a request can change them (invariant 2): requests carry relative force deltas that the
controller clamps to ``admittance`` bounds, and the limiter checks ``limits`` on its own.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from robot_agent.control.admittance import AdmittanceConfig
from robot_agent.control.kinematics import IkConfig
from robot_agent.control.limits import SafetyLimits
from robot_agent.daemon.config import DaemonConfig
from robot_agent.sim.cell import CellConfig
from robot_agent.sim.ultrasound import UltrasoundConfig


def _default_output_dir() -> Path:
    import os

    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "uspilot" / "exams"


class ExamSettings(BaseModel):
    """How the skills run an examination in the simulated cell."""

    #: Control-loop rate of every motion (Hz); the physics steps at the cell's timestep beneath it.
    control_rate_hz: float = Field(default=500.0, gt=0, le=2000)
    #: Ultrasound (and, during localisation, camera) frames are formed and streamed at about this rate.
    frame_rate_hz: float = Field(default=10.0, gt=0, le=60)
    #: Probe speed along the skin during a sweep (m/s).
    scan_speed_m_s: float = Field(default=0.01, gt=0, le=0.05)
    #: Skin-path points per metre of sweep (the IK follows them at the control rate in between).
    path_points_per_m: float = Field(default=400.0, gt=0)
    #: Camera render size for localisation (same field of view at any size).
    camera_width: int = Field(default=320, ge=64, le=1280)
    camera_height: int = Field(default=240, ge=48, le=960)
    #: Linear-array Doppler beam steering (degrees): a vessel parallel to the skin is at 90 degrees to an
    #: unsteered beam and shows no Doppler shift; sonographers steer ~20 degrees (or heel-toe the probe).
    doppler_steer_deg: float = Field(default=20.0, ge=0, le=30)
    #: ... and tilt the probe heel-toe along the vessel by this much, so that steering plus tilt bring
    #: the beam-to-flow angle under the 60 degrees angle correction needs (90 - 20 - 15 = 55).
    doppler_tilt_deg: float = Field(default=15.0, ge=0, le=25)
    #: Key frames kept per exam (the best-scoring ones go into the report).
    max_key_frames: int = Field(default=12, ge=1, le=200)
    #: Simulated time the patient is given to take a position or hold their breath is bounded by this.
    max_wait_s: float = Field(default=20.0, gt=0)
    #: Saved images (save_images) and report key frames are written under this folder.
    output_dir: Path = Field(default_factory=_default_output_dir)
    #: Pace the simulation to wall-clock time (``uspilot sim scan --realtime``); off runs as fast as it can.
    realtime: bool = False


class AgentSettings(BaseSettings):
    """Everything one robot PC is configured with."""

    model_config = SettingsConfigDict(env_prefix="USPILOT_AGENT_", env_nested_delimiter="__", extra="ignore")

    daemon: DaemonConfig = Field(default_factory=DaemonConfig)
    cell: CellConfig = Field(default_factory=CellConfig)
    admittance: AdmittanceConfig = Field(default_factory=AdmittanceConfig)
    limits: SafetyLimits = Field(default_factory=SafetyLimits)
    ik: IkConfig = Field(default_factory=IkConfig)
    ultrasound: UltrasoundConfig = Field(default_factory=UltrasoundConfig)
    exam: ExamSettings = Field(default_factory=ExamSettings)
