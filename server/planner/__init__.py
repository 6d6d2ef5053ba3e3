"""Planner: turns a robot command into a validated chain of API calls on an API graph."""
