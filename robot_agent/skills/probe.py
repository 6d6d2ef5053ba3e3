"""Probe handling: change the probe at the rack, apply coupling gel."""

from __future__ import annotations

from typing import Any

import numpy as np

from robot_agent.sim.cell import FLANGE_SITE, rack_site
from robot_agent.skills.context import SkillContext, SkillError

#: Simulated seconds the gel dispenser needs.
GEL_DISPENSE_S = 0.5
#: The flange comes down onto a rack slot vertically from this far above it.
RACK_CLEARANCE_M = 0.06


def _rack_joints(ctx: SkillContext, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions with the flange above and at the rack slot of ``kind`` (probe pointing down)."""
    world, kin = ctx.world, ctx.motion.kin
    site = world.model.site(rack_site(kind)).id  # type: ignore[arg-type]
    p = world.data.site_xpos[site].copy()
    R = world.data.site_xmat[site].reshape(3, 3).copy()
    above = kin.ik(p + np.array([0.0, 0.0, RACK_CLEARANCE_M]), R, world.q, frame=FLANGE_SITE)
    at = kin.ik(p, R, above.q, frame=FLANGE_SITE)
    if not (above.success and at.success):
        raise SkillError(f"change_probe: the {kind} probe's rack slot is out of reach")
    return above.q, at.q


def change_probe(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Lift off the patient, go to the rack, put the mounted probe down and take the other one."""
    probe = str(args["probe"])
    previous = ctx.world.mounted_probe
    if previous == probe:
        return {"probe": probe, "changed": False}
    motion = ctx.motion
    if ctx.world.in_contact():
        ctx.moved(motion.retract())
    # Park the mounted probe in its slot, then pick the other from its own slot.
    for kind, swap in ((previous, False), (probe, True)):
        above, at = _rack_joints(ctx, kind)
        ctx.moved(motion.move_to_joints(above, "probe_change"))
        ctx.moved(motion.move_to_joints(at, "probe_change"))
        if swap:
            ctx.world.mount_probe(probe)  # type: ignore[arg-type]
        ctx.moved(motion.move_to_joints(above, "probe_change"))
    ctx.moved(motion.move_to_joints(ctx.world.home_q, "probe_change"))
    ctx.state.gel_applied = False  # the new probe's face is dry
    ctx.imaging.latest = None
    return {"probe": probe, "changed": True, "previous": previous}


def apply_gel(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Dispense gel on the probe face (the dispenser sits at the rack; the arm pauses while it runs)."""
    ctx.moved(ctx.motion.hold(GEL_DISPENSE_S))
    ctx.state.gel_applied = True
    return {"gel_applied": True, "probe": ctx.world.mounted_probe}
