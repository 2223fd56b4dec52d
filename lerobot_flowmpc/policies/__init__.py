"""Policies: flow_matching and flowmpc."""
