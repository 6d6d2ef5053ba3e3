"""``uspilot loadtest``: drive the HTTP server on loopback and check it against the latency budget.

One job a module: ``budget`` (the typed ``deployments/latency_budget.yaml``), ``runner`` (concurrent
requests over httpx), ``stats`` (percentiles, throughput, error rate, per-stage summaries; pure),
``check`` (a run against a scenario's limits), ``report`` (rich tables or one JSON object) and ``cli``.
"""
