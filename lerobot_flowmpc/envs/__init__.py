"""ManiSkill environments for LeRobot (`--env.type=maniskill`)."""
