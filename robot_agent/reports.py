"""Reports to department streams: the :class:`~robot_agent.skills.context.ReportSink` over Redis."""

from __future__ import annotations

import redis

from shared.streams import ReportEnvelope, StreamNames, encode_entry

#: Reports are records a department reads; keep plenty, but bounded.
REPORTS_MAXLEN = 10_000


class RedisReportSink:
    def __init__(self, client: redis.Redis, names: StreamNames, maxlen: int = REPORTS_MAXLEN) -> None:
        self.client, self.names, self.maxlen = client, names, maxlen

    def publish_report(self, report: ReportEnvelope) -> str:
        entry = self.client.xadd(self.names.reports(report.department), encode_entry(report),
                                 maxlen=self.maxlen, approximate=True)
        return entry.decode() if isinstance(entry, bytes) else str(entry)
