"""Building the project's datasets: the Instruction Set (robot commands) and the Question Set (router)."""
