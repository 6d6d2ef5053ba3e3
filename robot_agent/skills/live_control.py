"""The live-control APIs when they arrive as plan steps rather than on the control stream.

Spoken "stop" while a scan runs goes to the control stream and reaches the motion loop within a cycle
(the daemon's guard). A *plan* made of these APIs runs between other plans, when nothing moves: an
``interrupt`` then holds the probe where it is until a ``continue`` arrives on the control stream (or the
wait bound passes, and the probe is lifted), force changes move the exam's set-point within the
controller's range, and ``emergency_stop`` halts and latches.
"""

from __future__ import annotations

from typing import Any

from robot_agent.skills.context import SkillContext, SkillError
from shared.streams import ControlEnvelope

#: While interrupted, the probe holds in slices this long so control is re-read between them.
HOLD_SLICE_S = 0.1


def interrupt(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    guard = ctx.guard
    if guard is None or not hasattr(guard, "held"):
        return {"held": False, "detail": "nothing to interrupt: no live control channel"}
    guard.held = True
    waited = 0.0
    while guard.held:
        if waited >= ctx.settings.exam.max_wait_s:
            raise SkillError(f"interrupt: no 'continue' within {ctx.settings.exam.max_wait_s:g} s; "
                             "the probe is lifted and the plan ends")
        ctx.moved(ctx.motion.hold(HOLD_SLICE_S))
        waited += HOLD_SLICE_S
    return {"held": True, "held_s": round(waited, 2)}


def continue_(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    guard = ctx.guard
    was_held = bool(getattr(guard, "held", False))
    if guard is not None and hasattr(guard, "held"):
        guard.held = False
    return {"resumed": was_held}


def _change_force(ctx: SkillContext, delta_n: float) -> dict[str, Any]:
    adm = ctx.motion.admittance
    before = float(adm.state.target_n if hasattr(adm.state, "target_n") else adm.state.setpoint_n)
    after = adm.request_setpoint(before + delta_n)
    return {"setpoint_before_n": round(before, 3), "setpoint_n": round(float(after), 3),
            "clamped": abs((before + delta_n) - after) > 1e-9}


def increase_force(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    return _change_force(ctx, float(args.get("delta_n", 1.0)))


def decrease_force(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    return _change_force(ctx, -float(args.get("delta_n", 1.0)))


def emergency_stop(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Halt and latch; the runner stops the arm where it is (no retract) and refuses motion until reset."""
    ctx.motion.hold(0.0)  # nothing is commanded beyond this cycle
    if ctx.guard is not None and hasattr(ctx.guard, "apply"):
        # The same path as an e-stop on the control stream, so the latch is persisted and survives restarts.
        ctx.guard.apply(ControlEnvelope(robot_id=ctx.robot_id, action="estop", reason="emergency_stop step"))
    return {"halted": True, "latched": bool(getattr(ctx.guard, "estopped", False))}
