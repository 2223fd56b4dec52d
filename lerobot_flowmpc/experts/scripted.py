"""Scripted privileged expert for ManiSkill PickCube-v1 / PickSingleYCB-v1 (Panda, end-effector control).

It reads ManiSkill's flat privileged state (tcp pose, object pose, goal, is_grasped; layout from
`lerobot_flowmpc.envs.maniskill.state_layout`) and runs a per-env phase machine:

    APPROACH  move the tcp above the object (gripper open)
    DESCEND   lower the tcp to the object's grasp height
    GRASP     close the gripper in place until ManiSkill reports a grasp
    CARRY     move so the object (not the tcp) reaches the goal
    HOLD      stay still at the goal (success at the end needs a static robot)

A missed grasp (no grasp after `grasp_timeout` closing steps) or a lost grasp during CARRY/HOLD sends
the env back to APPROACH. Supported control modes:
`pd_ee_delta_pos` (dx, dy, dz, gripper) and `pd_ee_delta_pose` (dx, dy, dz, rx, ry, rz, gripper; the
expert also turns the gripper about the vertical axis to align with the object's yaw). Actions are
normalized to [-1, 1] like ManiSkill's action space (1 = 0.1 m or 0.1 rad per step; gripper 1 open, -1
closed). Gripper yaw alignment is best effort (it does not gate the phases): the Panda's 8 cm opening
grasps the 4 cm cube at any yaw.
"""

from __future__ import annotations

import numpy as np

from lerobot_flowmpc.envs.maniskill import state_layout

APPROACH, DESCEND, GRASP, CARRY, HOLD = range(5)
PHASE_NAMES = ("approach", "descend", "grasp", "carry", "hold")
SUPPORTED_CONTROL_MODES = ("pd_ee_delta_pos", "pd_ee_delta_pose")
SUPPORTED_TASKS = ("PickCube-v1", "PickSingleYCB-v1")


def _yaw_of(quat_wxyz: np.ndarray) -> np.ndarray:
    """Heading of a frame's x axis in the world xy plane; quat_wxyz (N, 4) -> (N,) radians."""
    w, x, y, z = quat_wxyz.T
    r00 = 1 - 2 * (y * y + z * z)  # rotation-matrix entries of the x axis
    r10 = 2 * (x * y + w * z)
    return np.arctan2(r10, r00)


def _wrap(angle: np.ndarray, period: float) -> np.ndarray:
    """Wrap to [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


class ScriptedPickExpert:
    """Phase-machine pick-and-place expert acting on privileged state; see the module docstring."""

    def __init__(
        self,
        task: str = "PickCube-v1",
        control_mode: str = "pd_ee_delta_pos",
        hover_height: float = 0.06,
        min_grasp_height: float = 0.015,
        reach_tol: float = 0.01,
        goal_tol: float = 0.008,
        grasp_steps: int = 3,
        grasp_timeout: int = 8,
        gain: float = 1.0,
        max_step: float = 0.1,
        yaw_period: float = np.pi / 2,
    ):
        """Args: task / control_mode: the env's; hover_height: tcp height above the object during
        APPROACH (m); min_grasp_height: lowest tcp z while grasping (m); reach_tol: position tolerance to
        leave APPROACH / DESCEND (m); goal_tol: object-to-goal distance to enter HOLD (m); grasp_steps:
        minimum gripper-closing steps; grasp_timeout: closing steps without a grasp before retrying;
        gain: fraction of the position error commanded per step; max_step: metres (or radians) that
        action 1.0 means; yaw_period: symmetry period of the object's yaw used for gripper alignment in
        pd_ee_delta_pose."""
        if task not in SUPPORTED_TASKS:
            raise ValueError(f"ScriptedPickExpert supports tasks {list(SUPPORTED_TASKS)}, got {task!r}.")
        if control_mode not in SUPPORTED_CONTROL_MODES:
            raise ValueError(
                f"ScriptedPickExpert supports control modes {list(SUPPORTED_CONTROL_MODES)}, "
                f"got {control_mode!r}."
            )
        self.task, self.control_mode = task, control_mode
        self.layout = state_layout(task)
        self.state_dim = max(s.stop for s in self.layout.values())
        self.action_dim = 4 if control_mode == "pd_ee_delta_pos" else 7
        self.hover_height, self.min_grasp_height = hover_height, min_grasp_height
        self.reach_tol, self.goal_tol = reach_tol, goal_tol
        self.grasp_steps, self.grasp_timeout = grasp_steps, grasp_timeout
        self.gain, self.max_step, self.yaw_period = gain, max_step, yaw_period
        self.phase: np.ndarray | None = None  # (N,) int
        self.phase_steps: np.ndarray | None = None  # (N,) steps spent in the current phase

    def reset(self, env_ids: np.ndarray | list[int] | None = None) -> None:
        """Restart the phase machine of all envs (or only of `env_ids`)."""
        if env_ids is None or self.phase is None:
            self.phase = self.phase_steps = None
        else:
            self.phase[env_ids] = APPROACH
            self.phase_steps[env_ids] = 0

    def _field(self, state: np.ndarray, name: str) -> np.ndarray:
        return state[:, self.layout[name]]

    def act(self, environment_state: np.ndarray) -> np.ndarray:
        """Privileged state (N, D_priv) -> actions (N, action_dim) float32 in [-1, 1]."""
        state = np.asarray(environment_state, dtype=np.float64)
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(
                f"environment_state must have shape (N, {self.state_dim}) for {self.task}, got {state.shape}."
            )
        n = state.shape[0]
        if self.phase is None or self.phase.shape[0] != n:
            self.phase = np.full(n, APPROACH, dtype=np.int64)
            self.phase_steps = np.zeros(n, dtype=np.int64)
        tcp_pose = self._field(state, "extra/tcp_pose")  # (N, 7) p, q(wxyz)
        tcp, obj_pose = tcp_pose[:, :3], self._field(state, "extra/obj_pose")  # (N, 3), (N, 7)
        obj, goal = obj_pose[:, :3], self._field(state, "extra/goal_pos")  # (N, 3), (N, 3)
        grasped = self._field(state, "extra/is_grasped")[:, 0] > 0.5  # (N,)

        grasp_point = obj.copy()
        grasp_point[:, 2] = np.maximum(obj[:, 2], self.min_grasp_height)
        hover = grasp_point + np.array([0.0, 0.0, self.hover_height])
        yaw_err = _wrap(_yaw_of(obj_pose[:, 3:]) - _yaw_of(tcp_pose[:, 3:]), self.yaw_period)  # (N,)

        # Phase transitions (evaluated on the current state, then the action of the new phase is taken).
        old = self.phase.copy()
        ph = self.phase
        lost = ((ph == CARRY) | (ph == HOLD)) & ~grasped & (np.linalg.norm(obj - tcp, axis=1) > 0.03)
        ph[lost] = APPROACH
        xy_err = np.linalg.norm((hover - tcp)[:, :2], axis=1)
        above = (xy_err < self.reach_tol) & (np.abs(hover - tcp)[:, 2] < 2 * self.reach_tol)
        ph[(ph == APPROACH) & above] = DESCEND
        ph[(ph == DESCEND) & (np.linalg.norm(grasp_point - tcp, axis=1) < self.reach_tol)] = GRASP
        ph[(ph == GRASP) & grasped & (self.phase_steps >= self.grasp_steps)] = CARRY
        ph[(ph == GRASP) & ~grasped & (self.phase_steps >= self.grasp_timeout)] = APPROACH  # missed: retry
        obj_to_goal = goal - obj
        ph[(ph == CARRY) & (np.linalg.norm(obj_to_goal, axis=1) < self.goal_tol)] = HOLD
        self.phase_steps = np.where(ph == old, self.phase_steps + 1, 0)

        target = tcp.copy()  # (N, 3) desired tcp position
        target[ph == APPROACH] = hover[ph == APPROACH]
        target[ph == DESCEND] = grasp_point[ph == DESCEND]
        carry = (ph == CARRY) | (ph == HOLD)
        target[carry] = (tcp + obj_to_goal)[carry]  # move the held object onto the goal
        delta = np.clip(self.gain * (target - tcp) / self.max_step, -1.0, 1.0)  # (N, 3)
        gripper = np.where((ph == GRASP) | carry, -1.0, 1.0)[:, None]  # (N, 1)

        if self.control_mode == "pd_ee_delta_pos":
            action = np.concatenate([delta, gripper], axis=1)  # (N, 4)
        else:
            rot = np.zeros((n, 3))
            turning = (ph == APPROACH) | (ph == DESCEND)
            # The tcp points down, so a positive yaw of its x axis is a negative rotation command about z.
            rot[turning, 2] = np.clip(-self.gain * yaw_err[turning] / self.max_step, -1.0, 1.0)
            action = np.concatenate([delta, rot, gripper], axis=1)  # (N, 7)
        return action.astype(np.float32)


__all__ = ["ScriptedPickExpert", "PHASE_NAMES", "SUPPORTED_CONTROL_MODES", "SUPPORTED_TASKS"]
