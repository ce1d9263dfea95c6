"""HalfCheetah: a planar runner, in-distribution while it has not flipped over."""
from __future__ import annotations

import numpy as np

from sero_ros.tasks.base import Task, TaskSpec

# Upside down, from the study's OOD task.
_OOD_QPOS = np.array([0.0, -0.5, -2.879790833, 1.047196667, 0.0, 0.0, 0.0, 0.0, 0.0])
_NOISE = 0.1


def wrapped_pitch(rooty: float) -> float:
    """rooty brought once into [-pi, pi] (2 pi added or taken away), as the study does: a
    cheetah that turned over backwards and then forwards again is upright again."""
    if rooty > np.pi:
        return float(rooty - 2 * np.pi)
    if rooty < -np.pi:
        return float(rooty + 2 * np.pi)
    return float(rooty)


class HalfCheetah(Task):
    spec = TaskSpec(
        name="half_cheetah",
        env_prefix="HalfCheetah",
        model_file="half_cheetah.xml",
        frame_skip=5,
        dt=0.05,
        joint_names=("rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot",
                     "fthigh", "fshin", "ffoot"),
        floating_base=False,
        obs_size=17,
        action_size=6,
        ctrl_cost_weight=0.1,
        healthy_reward=0.0,
        aux_coef=3.0,
        upc_coef=0.5,
    )

    def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        position = qpos[1:].copy()
        position[1] = wrapped_pitch(qpos[2])
        return np.concatenate([position, qvel]).astype(np.float32)

    def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
        # rooty is the torso pitch; beyond +-pi/2 the front tip has gone over.
        return bool(-np.pi / 2 <= wrapped_pitch(qpos[2]) <= np.pi / 2)

    def normal_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                     init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = init_qpos + rng.uniform(-_NOISE, _NOISE, size=init_qpos.shape)
        qvel = init_qvel + _NOISE * rng.standard_normal(init_qvel.shape)
        return qpos, qvel

    def ood_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                  init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qvel = init_qvel + _NOISE * rng.standard_normal(init_qvel.shape)
        return _OOD_QPOS.copy(), qvel
