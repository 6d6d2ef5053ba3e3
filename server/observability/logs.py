"""Structured JSON logs, each line carrying the id of the request it belongs to.

The request id travels in a context variable, so a log call deep in the planner needs no argument
threading to say which request it served; worker threads get it copied by Starlette's threadpool.
"""

from __future__ import annotations

import logging
import re
import sys
from contextvars import ContextVar
from uuid import uuid4

from pythonjsonlogger.json import JsonFormatter

request_id_var: ContextVar[str] = ContextVar("request_id", default="-")
#: An incoming X-Request-ID is kept only if it is this tame; anything else gets a fresh id.
_CLIENT_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


def request_id_from(header: str | None) -> str:
    return header if header and _CLIENT_ID.match(header) else uuid4().hex


class _RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


def configure_logging(fmt: str, level: str) -> None:
    """One handler on the root logger: JSON lines (production) or plain text (a developer's terminal)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_RequestIdFilter())
    if fmt == "json":
        handler.setFormatter(JsonFormatter("%(asctime)s %(levelname)s %(name)s %(message)s %(request_id)s",
                                           rename_fields={"levelname": "level", "asctime": "time"}))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_uspilot", False)]:
        root.removeHandler(old)
    handler._uspilot = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())
