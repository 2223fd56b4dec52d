"""Privileged-state experts that generate demonstrations (scripted controller, SAC)."""
