"""Report drafts on the robot's draft stream: the :class:`~robot_agent.skills.context.ReportSink` over Redis.

The agent never writes to a department's stream: a report goes there only when an operator has read the
draft and signed it on the server, which adds the patient and the signer (docs/safety.md, H21).
"""

from __future__ import annotations

import redis

from shared.streams import ReportEnvelope, StreamNames, encode_entry

#: Drafts wait for a signature for at most a session's lifetime; keep plenty, but bounded.
REPORTS_MAXLEN = 10_000


class RedisReportSink:
    def __init__(self, client: redis.Redis, names: StreamNames, maxlen: int = REPORTS_MAXLEN) -> None:
        self.client, self.names, self.maxlen = client, names, maxlen

    def publish_report(self, report: ReportEnvelope) -> str:
        entry = self.client.xadd(self.names.report_drafts, encode_entry(report),
                                 maxlen=self.maxlen, approximate=True)
        return entry.decode() if isinstance(entry, bytes) else str(entry)
