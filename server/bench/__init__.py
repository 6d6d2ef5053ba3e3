"""Benchmarks behind ``uspilot bench``."""
