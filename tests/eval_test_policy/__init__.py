"""A minimal LeRobot policy plugin used only by the tests (`--env.discover_packages_path=eval_test_policy`).

`linear_test`: action = clip(W @ observation.state + b, -1, 1), one linear layer; nothing else.
"""

from eval_test_policy.configuration_linear_test import LinearTestConfig

__all__ = ["LinearTestConfig"]
