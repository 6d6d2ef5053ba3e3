"""/sessions/{id}/frame, /sessions/{id}/report and /robots/{id}/status: what the web console shows
beside the event stream. Viewer role (a bearer header, or ``?access_token=`` for an ``<img>``); signing a
report, which sends it to the department, needs an operator."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status

from server.api.deps import AuditDep, OperatorDep, StreamViewerDep, ViewerDep
from server.api.execution import LinkDep, robot_errors
from server.api.schemas import SignReportRequest
from server.execution.media import latest_frame, robot_status
from server.execution.reports import (
    NoReportError,
    ReportPatientError,
    ReportSignedError,
    session_report,
    sign_report,
)

router = APIRouter(tags=["console"])


@router.get("/sessions/{session_id}/frame", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}}}, 204: {"description": "no frame of this session yet"},
                       304: {"description": "the frame named in If-None-Match is still the latest"}},
            summary="The session's latest live ultrasound frame (JPEG), with its id as the ETag")
async def session_frame(session_id: str, request: Request, link: LinkDep, _who: StreamViewerDep) -> Response:
    try:
        frame = await latest_frame(link, await link.session(session_id))
    except Exception as exc:
        raise robot_errors(exc) from exc
    if frame is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    etag = f'"{frame.frame_id}"'
    headers = {"ETag": etag, "Cache-Control": "no-cache", "X-Frame-Id": frame.frame_id, "X-Frame-T": f"{frame.t:.3f}",
               "X-Step-Index": "" if frame.step_index is None else str(frame.step_index)}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return Response(content=frame.data, media_type=frame.media_type, headers=headers)


@router.get("/sessions/{session_id}/report", summary="The session's report (a draft until signed), with its key frames",
            responses={404: {"description": "no such session, or no report drafted yet"}})
async def report(session_id: str, link: LinkDep, _who: ViewerDep) -> dict[str, Any]:
    try:
        body = await session_report(link, await link.session(session_id))
    except Exception as exc:
        raise robot_errors(exc) from exc
    if body is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"session {session_id} has drafted no report (yet)")
    return body


@router.post("/sessions/{session_id}/report/sign", summary="Sign the session's draft report and send it to its "
             "department", responses={404: {"description": "no such session, or no report drafted yet"},
                                      409: {"description": "already signed (by whom, when)"},
                                      422: {"description": "no patient named for the report"}})
async def sign(session_id: str, link: LinkDep, who: OperatorDep, audit: AuditDep,
               body: SignReportRequest | None = None) -> dict[str, Any]:
    body = body or SignReportRequest()
    try:
        session = await link.session(session_id)
        await sign_report(link, audit, session, who.name, body.note, body.patient)
        out = await session_report(link, session)
    except NoReportError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"session {session_id} has drafted no report "
                            "(yet): it is drafted by the plan's publish_report step") from exc
    except ReportSignedError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from exc
    except ReportPatientError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from exc
    except Exception as exc:
        raise robot_errors(exc) from exc
    return out or {}


@router.get("/robots/{robot_id}/status", summary="Whether a robot is online, and whether its e-stop is latched")
async def robot(robot_id: str, link: LinkDep, _who: ViewerDep) -> dict[str, Any]:
    try:
        return await robot_status(link, robot_id)
    except Exception as exc:
        raise robot_errors(exc) from exc
