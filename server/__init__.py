"""USPilot inference service: intent router, planner, QA and the HTTP API around them."""
