"""What the service tells its operators: Prometheus metrics, structured logs, the audit stream."""
