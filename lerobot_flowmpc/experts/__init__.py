"""Privileged experts (demonstrators) acting on ManiSkill's flat state."""
