"""Helpers shared by the client programs (no science, no web layer: only what a client needs)."""
