"""Does a policy fit an env? `policy_env_mismatch(policy_cfg, env_cfg)` names the first input the env does not
produce (or produces in another shape) and an action size that differs, with the `--env.*` flag that fixes
it, before any episode runs; `flowmpc-eval` and `flowmpc-train-online` call it on the checkpoint's config."""

from __future__ import annotations

from dataclasses import replace

from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES

from lerobot_flowmpc.envs.configuration_maniskill import (
    CONTROL_MODE_ACTION_DIM,
    OBS_MODES,
    ManiSkillEnvConfig,
)


def env_policy_features(env_cfg: EnvConfig) -> dict[str, tuple[int, ...]]:
    """{policy feature key: shape as the policy sees it} of what the env produces (images CHW)."""
    fmap = env_cfg.features_map
    shapes = {}
    for key, ft in env_cfg.features.items():
        if key not in fmap:
            continue
        shape = tuple(ft.shape)
        if fmap[key].startswith(OBS_IMAGES):
            shape = (shape[2], shape[0], shape[1])  # env HWC -> policy CHW
        shapes[fmap[key]] = shape
    return shapes


def _obs_modes_giving(env_cfg: ManiSkillEnvConfig, key: str, shape: tuple[int, ...]) -> list[str]:
    """The obs modes of `env_cfg`'s task in which the env produces `key` with `shape`."""
    return [m for m in OBS_MODES if env_policy_features(replace(env_cfg, obs_mode=m)).get(key) == shape]


def _fix_for(env_cfg: EnvConfig, key: str, shape: tuple[int, ...]) -> str:
    """The env flags that would make the env produce `key` with `shape` (a hint; may be empty)."""
    if not isinstance(env_cfg, ManiSkillEnvConfig):
        return "use the env settings the policy was trained with"
    if key == ACTION:
        modes = [m for m, dim in CONTROL_MODE_ACTION_DIM.items() if (dim,) == shape]
        return f"pass --env.control_mode={' or '.join(modes)}" if modes else "no control mode has that size"
    if key.startswith(OBS_IMAGES):
        if env_cfg.obs_mode != "rgb":
            return "pass --env.obs_mode=rgb"
        return f"pass --env.camera_height={shape[1]} --env.camera_width={shape[2]}"
    modes = _obs_modes_giving(env_cfg, key, shape)
    if modes:
        return f"pass --env.obs_mode={modes[0]}"
    if not env_cfg.privileged_state and env_policy_features(replace(env_cfg, privileged_state=True)).get(key):
        return "pass --env.privileged_state=true"
    return "use the env settings the policy was trained with"


def policy_env_mismatch(
    input_features: dict[str, PolicyFeature], output_features: dict[str, PolicyFeature], env_cfg: EnvConfig
) -> str | None:
    """None when the env produces every policy input in its shape and takes actions of the policy's size;
    otherwise one line naming the first difference and the flag that fixes it."""
    env = env_policy_features(env_cfg)
    env_action = tuple(env_cfg.features[ACTION].shape) if ACTION in env_cfg.features else None
    mode = f"obs_mode={getattr(env_cfg, 'obs_mode', '?')!r}"
    for key, ft in input_features.items():
        shape = tuple(ft.shape)
        if key not in env:
            return (f"the policy reads '{key}' {shape} but the env ({mode}) does not produce it (it gives "
                    f"{sorted(k for k in env if k != ACTION)}): {_fix_for(env_cfg, key, shape)}")
        if env[key] != shape:
            return (f"the policy reads '{key}' of shape {shape} but the env ({mode}) gives {env[key]}: "
                    f"{_fix_for(env_cfg, key, shape)}")
    action = output_features.get(ACTION)
    if action is not None and env_action is not None and tuple(action.shape) != env_action:
        control = getattr(env_cfg, "control_mode", "?")
        return (f"the policy outputs actions of shape {tuple(action.shape)} but the env (control_mode="
                f"{control!r}) takes {env_action}: {_fix_for(env_cfg, ACTION, tuple(action.shape))}")
    return None
