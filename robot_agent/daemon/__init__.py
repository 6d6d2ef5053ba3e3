"""The robot PC's Redis Streams daemon: consumes plans, re-validates them against the graph, runs them
through a :class:`~robot_agent.daemon.protocol.StepRunner`, reports step events, publishes telemetry,
frames and heartbeats, and recovers from crashes and lost links without losing or repeating a step.

Imports only ``shared``, redis and the control-cycle interface: never ``server`` or torch.

Using it: implement :class:`StepRunner` (``run_step(ctx)`` calls ``ctx.guard.on_cycle(sample)`` every
control cycle and obeys RUN/HOLD/ABORT and ``setpoint_n``; ``safe_stop(reason)`` retracts and holds), then
``run_agent(DaemonConfig(...), runner)`` or ``python -m robot_agent.daemon run --runner module:factory``.
The guard forwards every cycle sample to telemetry; frames go through ``ctx.frames.publish_frame``.

Streams (``shared.streams.StreamNames``): reads ``commands`` (consumer group) and ``control`` (plain
XREAD from the latest id); writes ``events``, ``telemetry``, ``frames``, ``heartbeat``, ``audit`` (all
``MAXLEN ~``) and the ``done`` hash; the e-stop latch is ``{prefix}:{robot_id}:estop``
(``python -m robot_agent.daemon reset-estop`` or :meth:`Agent.reset_estop` clears it).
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
