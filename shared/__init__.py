"""USPilot's wire contract, shared by the GPU server and the robot PC.

Only stdlib, pydantic and jsonschema are imported here: the robot PC installs this package without torch.
"""

from shared.api_graph import ApiCall, ApiEdge, ApiGraph, ApiSpec
from shared.errors import EnvelopeError, GraphFormatError, GraphNotFoundError, UnknownApiError
from shared.graph_io import list_shipped_graphs, load_graph, load_shipped_graph, shipped_graphs_dir
from shared.plan import (
    Plan,
    PlanValidationError,
    PlanViolation,
    chain_edges,
    ensure_valid,
    validate_plan,
)
from shared.routing import Answer, Intent, RouteResult
from shared.streams import (
    MAX_ENTRY_BYTES,
    CommandEnvelope,
    ControlEnvelope,
    Envelope,
    ForceSummary,
    FrameEnvelope,
    HeartbeatEnvelope,
    PatientRef,
    ReportEnvelope,
    StepEventEnvelope,
    StreamNames,
    TelemetryBatchEnvelope,
    TelemetryEnvelope,
    TelemetrySample,
    decode_entry,
    encode_entry,
)
from shared.version import SCHEMA_VERSION

__all__ = [
    "MAX_ENTRY_BYTES",
    "SCHEMA_VERSION",
    "Answer",
    "ApiCall",
    "ApiEdge",
    "ApiGraph",
    "ApiSpec",
    "CommandEnvelope",
    "ControlEnvelope",
    "Envelope",
    "EnvelopeError",
    "ForceSummary",
    "FrameEnvelope",
    "GraphFormatError",
    "GraphNotFoundError",
    "HeartbeatEnvelope",
    "Intent",
    "PatientRef",
    "Plan",
    "PlanValidationError",
    "PlanViolation",
    "ReportEnvelope",
    "RouteResult",
    "StepEventEnvelope",
    "StreamNames",
    "TelemetryBatchEnvelope",
    "TelemetryEnvelope",
    "TelemetrySample",
    "UnknownApiError",
    "chain_edges",
    "decode_entry",
    "encode_entry",
    "ensure_valid",
    "list_shipped_graphs",
    "load_graph",
    "load_shipped_graph",
    "shipped_graphs_dir",
    "validate_plan",
]
