"""FlowMPC: FM proposals refined by MPPI with a learned world model."""
