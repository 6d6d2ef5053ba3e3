"""Emergencies first: text that describes a medical emergency happening now, detected before routing."""
