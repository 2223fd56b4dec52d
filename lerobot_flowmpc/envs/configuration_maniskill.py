"""`--env.type=maniskill`: ManiSkill3 tabletop tasks as a LeRobot evaluation environment.

The raw observation dict returned by the env (per env; a vector env adds a leading batch dim):

    {"pixels": {"base_camera": uint8 (H, W, 3)},   # obs_mode="rgb" only
     "agent_pos": float32 (D_state,),              # rgb: qpos, qvel, tcp_pose, goal_pos, is_grasped
                                                   # state: ManiSkill's flat privileged state
     "environment_state": float32 (D_priv,)}       # privileged_state=True only: ManiSkill's flat state

This module only declares the config (it does not import ManiSkill, so plugin discovery stays fast);
env construction lives in `lerobot_flowmpc.envs.maniskill`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_flowmpc import compat

# Flat privileged ("state") vector of each task, in ManiSkill 3.0.1's order: the state dict
# (`compat.maniskill_state_dict`) = {"agent": Panda.get_proprioception(), "extra": the task's extra
# observations} flattened depth-first. The env checks this table against the live state dict at
# construction (`derive_state_layout`).
STATE_KEYS: dict[str, tuple[tuple[str, int], ...]] = {
    "PickCube-v1": (
        ("agent/qpos", 9),
        ("agent/qvel", 9),
        ("extra/is_grasped", 1),
        ("extra/tcp_pose", 7),
        ("extra/goal_pos", 3),
        ("extra/obj_pose", 7),
        ("extra/tcp_to_obj_pos", 3),
        ("extra/obj_to_goal_pos", 3),
    ),
    "PickSingleYCB-v1": (
        ("agent/qpos", 9),
        ("agent/qvel", 9),
        ("extra/tcp_pose", 7),
        ("extra/goal_pos", 3),
        ("extra/is_grasped", 1),
        ("extra/tcp_to_goal_pos", 3),
        ("extra/obj_pose", 7),
        ("extra/tcp_to_obj_pos", 3),
        ("extra/obj_to_goal_pos", 3),
    ),
}
# Proprioceptive `observation.state` of obs_mode="rgb", in this order (never the object pose).
PROPRIO_KEYS: tuple[str, ...] = (
    "agent/qpos",
    "agent/qvel",
    "extra/tcp_pose",
    "extra/goal_pos",
    "extra/is_grasped",
)
# Action size of the Panda arm + gripper per supported ManiSkill control mode.
CONTROL_MODE_ACTION_DIM: dict[str, int] = {
    "pd_ee_delta_pos": 4,
    "pd_ee_delta_pose": 7,
    "pd_joint_delta_pos": 8,
    "pd_joint_pos": 8,
}
OBS_MODES: tuple[str, ...] = ("rgb", "state")
REWARD_MODES: tuple[str, ...] = ("sparse", "dense", "normalized_dense")
SIM_BACKENDS: tuple[str, ...] = ("auto", "cpu", "gpu")
# Cameras of the Panda (no wrist camera) in both tasks.
CAMERAS: tuple[str, ...] = ("base_camera",)
# Natural-language description per task (LeRobot passes `task_description` to language policies).
TASK_DESCRIPTIONS: dict[str, str] = {
    "PickCube-v1": "Pick up the red cube and move it to the green goal position.",
    "PickSingleYCB-v1": "Pick up the object and move it to the green goal position.",
}


def layout_slices(keys: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """Ordered (name, width) pairs -> {name: slice} into the concatenated vector."""
    out, start = {}, 0
    for name, width in keys:
        out[name] = slice(start, start + width)
        start += width
    return out


@EnvConfig.register_subclass("maniskill")
@dataclass
class ManiSkillEnvConfig(EnvConfig):
    """ManiSkill3 PickCube-v1 / PickSingleYCB-v1 with a Panda arm, as used by the FlowMPC paper."""

    # ManiSkill task id: one of STATE_KEYS (PickCube-v1, PickSingleYCB-v1).
    task: str | None = "PickCube-v1"
    # Control frequency of the task in Hz (ManiSkill's default for both tasks); used for videos/datasets.
    fps: int = 20
    # Steps per episode; terminations are ignored so every episode runs exactly this long.
    episode_length: int = 50
    # "rgb": base camera + proprioceptive state (paper); "state": ManiSkill's flat privileged state only.
    obs_mode: str = "rgb"
    # ManiSkill controller: pd_ee_delta_pos (4-D, default), pd_ee_delta_pose (7-D), pd_joint_delta_pos, ...
    control_mode: str = "pd_ee_delta_pos"
    # ManiSkill reward: "sparse" (binary success, the paper's), "dense" or "normalized_dense".
    reward_mode: str = "sparse"
    # Physics backend: "cpu" (one process per env), "gpu" (one batched physx_cuda env), "auto" (gpu if CUDA).
    sim_backend: str = "auto"
    # Width in pixels of every observation camera.
    camera_width: int = 128
    # Height in pixels of every observation camera.
    camera_height: int = 128
    # True: eval video frames from ManiSkill's render camera; False: the observation camera (blank if none).
    render: bool = True
    # Side in pixels of the (square) render camera used for eval videos when render=True.
    render_size: int = 256
    # Add `environment_state` = ManiSkill's flat privileged state (what experts read) to observations.
    privileged_state: bool = False
    # Std of the Gaussian noise ManiSkill adds to the initial robot joint positions.
    robot_init_qpos_noise: float = 0.02
    # {env feature: PolicyFeature}, built from the fields above in __post_init__ (LeRobot's EnvConfig).
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    # {env feature: LeRobot observation key}, set with `features`.
    features_map: dict[str, str] = field(default_factory=dict)

    @compat.reports_errors
    def __post_init__(self) -> None:
        if self.task not in STATE_KEYS:
            raise ValueError(f"Unknown ManiSkill task {self.task!r}; choose one of {sorted(STATE_KEYS)}.")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"Unsupported obs_mode {self.obs_mode!r}; choose one of {list(OBS_MODES)}.")
        if self.control_mode not in CONTROL_MODE_ACTION_DIM:
            raise ValueError(
                f"Unsupported control_mode {self.control_mode!r}; "
                f"choose one of {list(CONTROL_MODE_ACTION_DIM)}."
            )
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(
                f"Unsupported reward_mode {self.reward_mode!r}; choose one of {list(REWARD_MODES)}."
            )
        if self.sim_backend not in SIM_BACKENDS:
            raise ValueError(
                f"Unsupported sim_backend {self.sim_backend!r}; choose one of {list(SIM_BACKENDS)}."
            )
        for name in ("episode_length", "camera_width", "camera_height", "render_size", "fps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        self.features, self.features_map = self._build_features()

    # ---- shapes --------------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        """Size of one action in the configured control mode."""
        return CONTROL_MODE_ACTION_DIM[self.control_mode]

    @property
    def state_layout(self) -> dict[str, slice]:
        """{name: slice} of ManiSkill's flat privileged state vector (`environment_state`)."""
        return layout_slices(STATE_KEYS[self.task])

    @property
    def state_dim(self) -> int:
        """Size of ManiSkill's flat privileged state vector."""
        return sum(width for _, width in STATE_KEYS[self.task])

    @property
    def proprio_layout(self) -> dict[str, slice]:
        """{name: slice} of the proprioceptive `agent_pos` vector of obs_mode="rgb"."""
        widths = dict(STATE_KEYS[self.task])
        return layout_slices(tuple((k, widths[k]) for k in PROPRIO_KEYS))

    @property
    def agent_pos_dim(self) -> int:
        """Size of `agent_pos` (observation.state) in the configured obs_mode."""
        if self.obs_mode == "rgb":
            return sum(s.stop - s.start for s in self.proprio_layout.values())
        return self.state_dim

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the observation cameras the env returns (empty in obs_mode="state")."""
        return CAMERAS if self.obs_mode == "rgb" else ()

    @property
    def task_description(self) -> str:
        """Natural-language description of the task."""
        return TASK_DESCRIPTIONS[self.task]

    def _build_features(self) -> tuple[dict[str, PolicyFeature], dict[str, str]]:
        features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,))}
        features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in self.cameras:
            features[f"pixels/{cam}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.camera_height, self.camera_width, 3)
            )
            features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(self.agent_pos_dim,))
        if self.privileged_state:
            features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(self.state_dim,))
            features_map["environment_state"] = OBS_ENV_STATE
        return features, features_map

    # ---- construction --------------------------------------------------------------------------
    @property
    def resolved_sim_backend(self) -> str:
        """"cpu" or "gpu" ("auto" picks gpu when CUDA is available)."""
        if self.sim_backend != "auto":
            return self.sim_backend
        import torch

        return "gpu" if torch.cuda.is_available() else "cpu"

    @property
    def gym_kwargs(self) -> dict:
        """Keyword arguments for ManiSkill's `gym.make` (one env; see `maniskill.make_maniskill_env`)."""
        from lerobot_flowmpc.envs.maniskill import maniskill_make_kwargs

        return maniskill_make_kwargs(self, num_envs=1, sim_backend="cpu")

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{"maniskill": {0: VectorEnv}}: CPU: a gym vector env of single envs; GPU: one batched env."""
        from lerobot_flowmpc.envs.maniskill import make_vector_env

        return {self.type: {0: make_vector_env(self, n_envs, use_async_envs)}}
