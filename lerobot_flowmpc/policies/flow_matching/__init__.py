"""Flow Matching policy (``--policy.type=flow_matching``)."""

from .configuration_flow_matching import FlowMatchingConfig

__all__ = ["FlowMatchingConfig"]
