"""Simulated sensors: each turns simulator state into what the field hardware would report."""
