"""Audits how each session ended, whether or not anybody is watching it.

The agent records a plan's outcome in its done hash; this loop, run by every server replica, finds
the sessions started here whose outcome is recorded and writes one ``outcome`` audit entry each (the
claim in :meth:`AuditLog.claim_outcome` makes it exactly one across replicas).
"""

from __future__ import annotations

import asyncio
import logging

import redis

from server.execution.link import FINAL, RobotLink, UnknownSessionError
from server.observability.audit import AuditLog

log = logging.getLogger(__name__)


async def audit_finished_sessions(link: RobotLink, audit: AuditLog) -> int:
    """One pass: audit every open session that has ended; the number audited."""
    done = 0
    for session_id in await audit.open_sessions():
        try:
            session = await link.session(session_id)
        except UnknownSessionError:  # expired before it ended: say so rather than drop it silently
            if await audit.claim_outcome(session_id):
                await audit.record("outcome", "agent", session_id=session_id, status="unknown",
                                   detail="session record expired before an outcome was seen")
                done += 1
            continue
        state = await link.state(session)
        if state["status"] in FINAL and await audit.claim_outcome(session_id):
            await audit.record("outcome", "agent", session_id=session_id, robot_id=session.robot_id,
                               plan_id=session.plan_id, status=state["status"], outcome=state["outcome"],
                               steps=[{"api": s["api"], "status": s["status"]} for s in state["steps"]])
            done += 1
    return done


async def outcome_auditor(link: RobotLink, audit: AuditLog, poll_s: float) -> None:
    """Run :func:`audit_finished_sessions` every ``poll_s`` until cancelled; Redis outages are waited out."""
    while True:
        try:
            await audit_finished_sessions(link, audit)
        except redis.RedisError as exc:
            log.warning("outcome audit pass skipped: %s", exc)
        except Exception:  # noqa: BLE001 - the loop must outlive one bad record
            log.exception("outcome audit pass failed")
        await asyncio.sleep(poll_s)
