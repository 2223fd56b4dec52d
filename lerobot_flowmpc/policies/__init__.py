"""LeRobot policies of lerobot_flowmpc."""
