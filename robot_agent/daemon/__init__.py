"""The robot PC's Redis Streams daemon: consumes plans, re-validates them against the graph, runs them
through a :class:`~robot_agent.daemon.protocol.StepRunner`, reports step events, publishes telemetry,
frames and heartbeats, and recovers from crashes and lost links without losing or repeating a step.

Imports only ``shared``, redis and the control-cycle interface: never ``server`` or torch.
"""

from robot_agent.daemon.agent import Agent, run_agent
from robot_agent.daemon.config import DaemonConfig, StreamLimits
from robot_agent.daemon.control_inbox import ControlGuard, ControlInbox
from robot_agent.daemon.protocol import StepContext, StepOutcome, StepRunner
from robot_agent.daemon.publisher import EventPublisher, FramePublisher, LinkState, TelemetryPublisher

__all__ = [
    "Agent",
    "ControlGuard",
    "ControlInbox",
    "DaemonConfig",
    "EventPublisher",
    "FramePublisher",
    "LinkState",
    "StepContext",
    "StepOutcome",
    "StepRunner",
    "StreamLimits",
    "TelemetryPublisher",
    "run_agent",
]
