"""Entry module for LeRobot plugin discovery: importing it registers every lerobot_flowmpc type."""
import lerobot_flowmpc  # noqa: F401
