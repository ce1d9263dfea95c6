"""Ant: a quadruped on a free joint, in-distribution while its torso is up and not flipped."""
from __future__ import annotations

import numpy as np

from sero_ros.tasks.base import Task, TaskSpec

_NOISE = 0.1
_QUAT = slice(3, 7)  # torso orientation (w, x, y, z) in the free joint's qpos
_FLIP = np.array([0.0, 1.0, 0.0, 0.0])  # rotation by pi about the world x axis
_OOD_HEIGHT = 0.25


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


class Ant(Task):
    spec = TaskSpec(
        name="ant",
        env_prefix="Ant",
        model_file="ant.xml",
        frame_skip=5,
        dt=0.05,
        joint_names=("hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3",
                     "hip_4", "ankle_4"),
        floating_base=True,
        obs_size=27,
        action_size=8,
        ctrl_cost_weight=0.5,
        healthy_reward=1.0,
        aux_coef=1.0,
        upc_coef=0.1,
        own_criterion_epsilon=0.3,  # the study's SeRO+OC script for Ant; 0.4 for the others
    )

    def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        return np.concatenate([qpos[2:], qvel]).astype(np.float32)

    def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            return False
        w, x, y, z = qpos[_QUAT]
        # World z component of the torso's z axis (R[2,2]), scaled by |q|^2 so an
        # unnormalised quaternion gives the same sign: positive means tilt under 90 degrees.
        upright = w * w - x * x - y * y + z * z > 0.0
        return bool(0.2 <= qpos[2] <= 1.5 and upright)

    def normal_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                     init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = init_qpos + rng.uniform(-_NOISE, _NOISE, size=init_qpos.shape)
        # The noise also perturbs the quaternion; normalise it so it is a valid rotation
        # (MuJoCo would normalise it silently on the first step otherwise).
        qpos[_QUAT] /= np.linalg.norm(qpos[_QUAT])
        qvel = init_qvel + _NOISE * rng.standard_normal(init_qvel.shape)
        return qpos, qvel

    def ood_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                  init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = init_qpos.copy()
        qpos[_QUAT] = _quat_mul(_FLIP, init_qpos[_QUAT])  # left product: a world-frame rotation
        qpos[2] = _OOD_HEIGHT
        return qpos, np.zeros_like(init_qvel)
