"""Training commands: ``uspilot train router`` (and, later, adapters and the planner)."""
