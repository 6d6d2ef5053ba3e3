"""A session's report: the agent's draft, and the operator's signature that sends it to the department.

The agent only drafts (``publish_report`` writes to the robot's draft stream). A person reads the draft
(findings, what happened during the exam, the measurements, the key frames) and signs it; the signature
names the patient the session was run for and the signer, and is written in one Redis transaction with
the department's copy and its audit entry, so a report is never sent unsigned, never signed twice, and
never signed without a record of who signed (docs/safety.md, H21).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import redis

from server.execution.link import RobotLink, Session
from server.execution.media import key_frames
from server.observability.audit import AuditLog
from shared.errors import EnvelopeError
from shared.streams import PatientRef, ReportEnvelope, decode_entry, encode_entry

#: How far before the session's start (s) a draft is looked for: the robot PC's clock may run behind.
CLOCK_SLACK_S = 60.0


class NoReportError(LookupError):
    """The session's plan has not drafted a report (yet), or the plan has no ``publish_report`` step."""


class ReportSignedError(RuntimeError):
    """The report was signed already: a report is signed once, by one person."""


class ReportPatientError(ValueError):
    """A report cannot be signed without the patient it is for, nor for another patient than the session's."""


def _signed_key(link: RobotLink, session_id: str) -> str:
    return f"{link.prefix}:report-signed:{session_id}"


async def draft_report(link: RobotLink, session: Session) -> ReportEnvelope | None:
    """The newest draft this session's plan wrote, None until the agent has written one."""
    names = link.names(session.robot_id)
    since_ms = int((session.created_at - CLOCK_SLACK_S) * 1000)
    for _id, fields in await link.redis.xrevrange(names.report_drafts, min=f"{max(0, since_ms)}-0"):
        try:
            env = decode_entry(fields)
        except EnvelopeError:
            continue
        if isinstance(env, ReportEnvelope) and env.plan_id == session.plan_id \
                and env.sent_at.timestamp() >= session.created_at - CLOCK_SLACK_S:
            return env
    return None


async def signed_report(link: RobotLink, session: Session) -> ReportEnvelope | None:
    raw = await link.redis.get(_signed_key(link, session.session_id))
    return None if raw is None else ReportEnvelope.model_validate_json(raw)


async def session_report(link: RobotLink, session: Session) -> dict[str, Any] | None:
    """The signed report, or else the draft with the session's patient, plus the key frames still on the
    frames stream as data URLs; None until the agent has drafted it."""
    report = await signed_report(link, session)
    if report is None:
        draft = await draft_report(link, session)
        if draft is None:
            return None
        report = draft.model_copy(update={"patient": session.patient, "session_id": session.session_id})
    body = report.model_dump(mode="json")
    body["key_frames"] = await key_frames(link, session, report.key_frame_ids)
    return body


def _patient_for(session: Session, given: PatientRef | None) -> PatientRef:
    if session.patient is not None and given is not None and given.patient_id != session.patient.patient_id:
        raise ReportPatientError(f"this session was run for patient {session.patient.patient_id}, not "
                                 f"{given.patient_id}: a report is signed for the patient it was run for")
    patient = session.patient or given
    if patient is None:
        raise ReportPatientError("the session names no patient: give the patient (patient_id, display_name) "
                                 "with the signature")
    return patient


async def sign_report(link: RobotLink, audit: AuditLog, session: Session, signer: str, note: str = "",
                      patient: PatientRef | None = None) -> ReportEnvelope:
    """Sign the session's draft as ``signer`` and send it to its department, with its audit entry, in one
    transaction; a second signature (or two at once) is refused with who signed first."""
    key = _signed_key(link, session.session_id)
    async with link.redis.pipeline(transaction=True) as tx:
        try:
            await tx.watch(key)
            earlier = await tx.get(key)
            if earlier is not None:
                _raise_signed(ReportEnvelope.model_validate_json(earlier))
            draft = await draft_report(link, session)
            if draft is None:
                raise NoReportError(session.session_id)
            signed = ReportEnvelope.model_validate({
                **draft.model_dump(), "sent_at": datetime.now(UTC), "status": "signed",
                "patient": _patient_for(session, patient).model_dump(), "session_id": session.session_id,
                "signed_by": signer, "signed_at": datetime.now(UTC), "operator_note": note})
            tx.multi()
            tx.set(key, signed.model_dump_json(), ex=link.settings.session_ttl_s)
            tx.xadd(link.names(session.robot_id).reports(signed.department), encode_entry(signed))
            if audit.enabled:  # the signature's record, in the same transaction as what it records
                tx.xadd(audit.stream, audit.fields("report-signed", signer, {
                    "session_id": session.session_id, "report_id": signed.report_id, "plan_id": signed.plan_id,
                    "department": signed.department,
                    "patient_id": signed.patient.patient_id if signed.patient else None, "note": bool(note)}))
            await tx.execute()
        except redis.WatchError:  # someone signed between our read and our write
            done = await signed_report(link, session)
            if done is None:
                raise
            _raise_signed(done)
    return signed


def _raise_signed(report: ReportEnvelope) -> None:
    when = f"{report.signed_at:%Y-%m-%d %H:%M:%S} UTC" if report.signed_at else "earlier"
    raise ReportSignedError(f"the report was already signed by {report.signed_by} at {when} and sent to "
                            f"{report.department}")

