"""Redis stream names and the envelopes carried on them.

No redis import here: entries are encoded to and decoded from plain field dicts, so the contract stays
testable and installable without a client library. This is the one place stream names are derived.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import partial
from typing import Annotated, Any, Literal
from uuid import uuid4

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from shared.errors import EnvelopeError
from shared.plan import Plan
from shared.version import SCHEMA_VERSION, check_schema_version

# Redis allows far bigger entries; a command plan or a telemetry sample is a few KiB. Anything near this
# size is a bug or an attack, and is refused before it is parsed.
MAX_ENTRY_BYTES = 1024 * 1024

# Conservative on purpose: these end up in Redis keys and in SCAN patterns, where ':' separates parts and
# '*', '?', '[' are glob characters.
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def _check_id(what: str, value: str) -> str:
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise ValueError(
            f"invalid {what} {value!r}: use 1-64 letters, digits, '_', '.' or '-', starting with a letter "
            "or digit (no ':' or whitespace)"
        )
    return value


@dataclass(frozen=True)
class StreamNames:
    """The Redis stream keys of one robot: ``{prefix}:{robot_id}:{kind}``."""

    robot_id: str
    prefix: str = "uspilot"

    def __post_init__(self) -> None:
        _check_id("robot_id", self.robot_id)
        _check_id("stream prefix", self.prefix)

    @classmethod
    def for_robot(cls, robot_id: str, prefix: str = "uspilot") -> StreamNames:
        return cls(robot_id=robot_id, prefix=prefix)

    def _key(self, kind: str) -> str:
        return f"{self.prefix}:{self.robot_id}:{kind}"

    @property
    def commands(self) -> str:
        """Plans to execute (CommandEnvelope), read by the agent's consumer group."""
        return self._key("commands")

    @property
    def control(self) -> str:
        """Live control (ControlEnvelope), read by the agent every control cycle."""
        return self._key("control")

    @property
    def events(self) -> str:
        """Step progress (StepEventEnvelope), written by the agent."""
        return self._key("events")

    @property
    def telemetry(self) -> str:
        """Force and pose samples (TelemetryEnvelope), written by the agent."""
        return self._key("telemetry")

    @property
    def heartbeat(self) -> str:
        """Liveness of server and agent (HeartbeatEnvelope)."""
        return self._key("heartbeat")

    @property
    def emergency(self) -> str:
        """E-stops only (ControlEnvelope, action "estop"), sent here as well as on the control stream:
        the agent reads it in the same poll, first, so a flood of control entries cannot delay one."""
        return self._key("emergency")

    @property
    def server_heartbeat(self) -> str:
        """The server's liveness for this robot (HeartbeatEnvelope, source "server"): the agent stops
        safely when it goes quiet during skin contact. Its own stream, so the server's beats can never
        make an agent look alive, nor the agent's the server."""
        return self._key("server_heartbeat")

    @property
    def audit(self) -> str:
        """Copies of what was accepted or refused, for later review."""
        return self._key("audit")

    @property
    def frames(self) -> str:
        """Compressed ultrasound and camera frames (FrameEnvelope), ~10 Hz, trimmed to a bounded length."""
        return self._key("frames")

    @property
    def done(self) -> str:
        """The agent's record of completed steps (a Redis hash keyed by idempotency key and step)."""
        return self._key("done")

    @property
    def latch(self) -> str:
        """The robot's stop latch (a string key, shared/latch.py): set by an e-stop or a protective stop,
        cleared only by an operator's audited reset; while it exists the agent refuses every command."""
        return self._key("estop")

    @property
    def report_drafts(self) -> str:
        """Reports as the agent drafts them (ReportEnvelope, status "draft"): nothing reaches a department
        until an operator has read and signed the draft on the server (docs/safety.md, H21)."""
        return self._key("report_drafts")

    def reports(self, department: str) -> str:
        """Signed examination reports (ReportEnvelope, status "signed") for one hospital department; shared
        by all robots, written only by the server when an operator signs a draft."""
        return f"{self.prefix}:reports:{_check_id('department', department)}"

    def all(self) -> tuple[str, ...]:
        """Every per-robot key of this robot, e.g. to trim or delete them together."""
        return (
            self.commands, self.control, self.emergency, self.events, self.telemetry, self.heartbeat,
            self.server_heartbeat, self.audit, self.frames, self.done, self.latch, self.report_drafts,
        )


class _EnvelopeBase(BaseModel):
    """Fields every entry carries; NaN/inf are refused because JSON cannot carry them faithfully."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    schema_version: int = SCHEMA_VERSION
    sent_at: AwareDatetime = Field(default_factory=partial(datetime.now, UTC))
    robot_id: str

    _check_version = field_validator("schema_version")(check_schema_version)

    @field_validator("robot_id")
    @classmethod
    def _check_robot_id(cls, robot_id: str) -> str:
        return _check_id("robot_id", robot_id)


class CommandEnvelope(_EnvelopeBase):
    """A plan for the agent to run; the idempotency key lets it refuse to run the same command twice."""

    kind: Literal["command"] = "command"
    idempotency_key: str = Field(min_length=1, max_length=200)
    plan: Plan


ControlAction = Literal["interrupt", "continue", "increase_force", "decrease_force", "estop"]
_FORCE_ACTIONS = frozenset({"increase_force", "decrease_force"})


class ControlEnvelope(_EnvelopeBase):
    """A live control command; force changes are relative, the agent clamps to its own absolute limits."""

    kind: Literal["control"] = "control"
    action: ControlAction
    delta_n: float | None = Field(default=None, gt=0)
    reason: str = ""
    command_id: str = Field(default_factory=lambda: uuid4().hex, min_length=1)

    @model_validator(mode="after")
    def _delta_matches_action(self) -> ControlEnvelope:
        if self.action in _FORCE_ACTIONS and self.delta_n is None:
            raise ValueError(f"{self.action} needs delta_n (newtons, > 0)")
        if self.action not in _FORCE_ACTIONS and self.delta_n is not None:
            raise ValueError(f"{self.action} takes no delta_n")
        return self


Vec3 = tuple[float, float, float]


class TelemetryEnvelope(_EnvelopeBase):
    """One force/pose sample; images travel separately and are referenced by ``frame_id``."""

    kind: Literal["telemetry"] = "telemetry"
    t: float = Field(ge=0)  # seconds of monotonic (sim) time
    force_n: Vec3
    torque_nm: Vec3
    setpoint_n: float
    tcp_pose: list[float] = Field(min_length=7, max_length=7)  # x, y, z, qw, qx, qy, qz
    plan_id: str | None = None
    step_index: int | None = None
    frame_id: str | None = None


class TelemetrySample(BaseModel):
    """One control-cycle sample inside a TelemetryBatchEnvelope (no envelope fields: the batch has them)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    t: float = Field(ge=0)
    force_n: Vec3
    torque_nm: Vec3
    setpoint_n: float
    tcp_pose: list[float] = Field(min_length=7, max_length=7)


#: A batch is bounded so one entry stays far below MAX_ENTRY_BYTES (a sample is ~250 bytes of JSON).
MAX_TELEMETRY_BATCH = 1000


class TelemetryBatchEnvelope(_EnvelopeBase):
    """Force/torque and pose at the control rate, sent in batches so 100+ Hz costs ~10 XADDs a second."""

    kind: Literal["telemetry_batch"] = "telemetry_batch"
    plan_id: str | None = None
    step_index: int | None = None
    samples: list[TelemetrySample] = Field(min_length=1, max_length=MAX_TELEMETRY_BATCH)


class FrameEnvelope(_EnvelopeBase):
    """One compressed image: an ultrasound B-mode frame or a camera frame, base64 of JPEG or PNG bytes."""

    kind: Literal["frame"] = "frame"
    frame_id: str = Field(min_length=1, max_length=200)
    source: Literal["ultrasound", "camera_rgb", "camera_depth"]
    t: float = Field(ge=0)
    encoding: Literal["jpeg", "png"]
    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    data_b64: str = Field(min_length=1)
    plan_id: str | None = None
    step_index: int | None = None


class ForceSummary(BaseModel):
    """How the contact force behaved during the scans of one examination."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    setpoint_n: float
    mean_n: float
    max_n: float
    rmse_n: float
    in_contact_s: float = Field(ge=0)


#: A patient's identifier as the clinic writes it (an MRN, an accession number): no spaces or markup.
PATIENT_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-/]{0,63}$"


class PatientRef(BaseModel):
    """Who an examination is for, as the operator entered or chose it before the run: an identifier and a
    display name. The project ships no patient data; a test uses made-up ones."""

    model_config = ConfigDict(frozen=True, extra="forbid", str_strip_whitespace=True)

    patient_id: str = Field(pattern=PATIENT_ID_PATTERN, description="the clinic's identifier (MRN, accession)")
    display_name: str = Field(min_length=1, max_length=120, description="the name the operator reads back")
    exam: str = Field(default="", max_length=200, description="what was ordered, in the clinic's words")

    @field_validator("display_name", "exam")
    @classmethod
    def _printable(cls, text: str) -> str:
        if any(not ch.isprintable() for ch in text):
            raise ValueError("use printable characters only (no control characters or line breaks)")
        return text


ReportStatus = Literal["draft", "signed"]


class ReportEnvelope(_EnvelopeBase):
    """An examination report. ``publish_report`` writes it as a *draft* to the robot's draft stream; only
    an operator's signature on the server sends it, with the patient and the signer, to the department.

    ``events`` says what happened during the exam in plain sentences (pauses, force changes, stops), so a
    reader of the report knows the images were taken under changed conditions."""

    kind: Literal["report"] = "report"
    report_id: str = Field(default_factory=lambda: uuid4().hex, min_length=1)
    plan_id: str
    department: str
    organ: str | None = None
    findings: list[str] = Field(default_factory=list)
    events: list[str] = Field(default_factory=list)
    measurements: dict[str, float] = Field(default_factory=dict)
    key_frame_ids: list[str] = Field(default_factory=list)
    force: ForceSummary | None = None
    status: ReportStatus = "draft"
    patient: PatientRef | None = None
    session_id: str | None = None
    signed_by: str | None = None
    signed_at: AwareDatetime | None = None
    operator_note: str = Field(default="", max_length=2000)

    @model_validator(mode="after")
    def _signed_has_signer(self) -> ReportEnvelope:
        if self.status == "signed" and (self.signed_by is None or self.signed_at is None or self.patient is None):
            raise ValueError("a signed report names its signer, the time of signing and the patient")
        return self


class HeartbeatEnvelope(_EnvelopeBase):
    """Liveness of one side; ``seq`` lets the peer see missed beats and restarts (it starts again at 0)."""

    kind: Literal["heartbeat"] = "heartbeat"
    source: Literal["server", "agent"]
    seq: int = Field(ge=0)
    state: str = "ok"
    #: The pressing set-point (N) every new exam starts at (agent beats of a force-controlled runner), so a
    #: console can say it before Run; live changes during an exam do not change it.
    exam_setpoint_n: float | None = Field(default=None, gt=0)


StepStatus = Literal["accepted", "started", "completed", "failed", "interrupted", "skipped", "rejected"]


class StepEventEnvelope(_EnvelopeBase):
    """Progress of one step of one command, written by the agent."""

    kind: Literal["step_event"] = "step_event"
    plan_id: str
    idempotency_key: str = Field(min_length=1)
    step_index: int = Field(ge=0)
    api: str
    status: StepStatus
    detail: str = ""
    #: What a completed step produced (a measurement, a frame id, the new set-point), JSON-able.
    result: dict[str, Any] = Field(default_factory=dict)


Envelope = Annotated[
    CommandEnvelope
    | ControlEnvelope
    | TelemetryEnvelope
    | TelemetryBatchEnvelope
    | FrameEnvelope
    | ReportEnvelope
    | HeartbeatEnvelope
    | StepEventEnvelope,
    Field(discriminator="kind"),
]
_ENVELOPE_TYPES = (
    CommandEnvelope,
    ControlEnvelope,
    TelemetryEnvelope,
    TelemetryBatchEnvelope,
    FrameEnvelope,
    ReportEnvelope,
    HeartbeatEnvelope,
    StepEventEnvelope,
)
ENVELOPE_KINDS: frozenset[str] = frozenset(t.model_fields["kind"].default for t in _ENVELOPE_TYPES)
_ENVELOPE_ADAPTER: TypeAdapter[Envelope] = TypeAdapter(Envelope)


def encode_entry(env: Envelope) -> dict[str, str]:
    """Fields for XADD: the version and kind stay readable without parsing the body."""
    return {"v": str(SCHEMA_VERSION), "kind": env.kind, "body": env.model_dump_json()}


def decode_entry(fields: Mapping[bytes | str, bytes | str]) -> Envelope:
    """Parse fields read back from a stream; anything doubtful raises EnvelopeError, never acts."""
    text = {_text(k, "field name"): v for k, v in fields.items()}
    missing = [name for name in ("v", "kind", "body") if name not in text]
    if missing:
        raise EnvelopeError(f"stream entry lacks field(s) {missing}; it has {sorted(text)}")
    body = text["body"]
    if not isinstance(body, bytes | str):
        raise EnvelopeError(f"stream entry body must be bytes or str, not {type(body).__name__}")
    size = len(body) if isinstance(body, bytes) else len(body.encode("utf-8"))
    if size > MAX_ENTRY_BYTES:
        raise EnvelopeError(f"stream entry body is {size} bytes, over the {MAX_ENTRY_BYTES}-byte limit")
    version = _text(text["v"], "field 'v'")
    if version != str(SCHEMA_VERSION):
        raise EnvelopeError(f"stream entry has schema version {version!r}; this side speaks {SCHEMA_VERSION}")
    kind = _text(text["kind"], "field 'kind'")
    if kind not in ENVELOPE_KINDS:
        raise EnvelopeError(f"stream entry has unknown kind {kind!r}; known: {sorted(ENVELOPE_KINDS)}")
    try:
        env = _ENVELOPE_ADAPTER.validate_json(body)
    except ValidationError as exc:
        raise EnvelopeError(f"stream entry of kind {kind!r} has an invalid body: {_summary(exc)}") from None
    if env.kind != kind:
        raise EnvelopeError(f"stream entry says kind {kind!r} but its body is a {env.kind!r} envelope")
    return env


def _text(value: object, what: str) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError:
            raise EnvelopeError(f"stream entry {what} is not UTF-8") from None
    raise EnvelopeError(f"stream entry {what} must be bytes or str, not {type(value).__name__}")


def _summary(exc: ValidationError) -> str:
    """A short, input-free description: bodies can be large and must not flood logs."""
    errors = exc.errors(include_url=False, include_input=False)
    if errors and errors[0]["type"] == "json_invalid":
        return "not valid JSON"
    parts = [f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in errors[:5]]
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more
