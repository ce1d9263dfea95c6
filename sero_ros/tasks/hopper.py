"""Hopper: a planar one-legged hopper, in-distribution while upright and high enough."""
from __future__ import annotations

import numpy as np

from sero_ros.tasks.base import PlanarWalker, TaskSpec


class Hopper(PlanarWalker):
    # Lying face up, from the study's OOD task.
    ood_qpos = np.array([-1.27287638, 0.10, -1.745327778, 0.0, 0.0, 0.0])
    spec = TaskSpec(
        name="hopper",
        env_prefix="Hopper",
        model_file="hopper.xml",
        frame_skip=4,
        dt=0.008,
        joint_names=("rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"),
        floating_base=False,
        obs_size=11,
        action_size=3,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        aux_coef=0.5,
        upc_coef=0.5,
    )

    def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            return False
        bounded = np.all(np.abs(qpos[2:]) < 100.0) and np.all(np.abs(qvel) < 100.0)
        return bool(bounded and qpos[1] > 0.7 and abs(qpos[2]) < 0.2)
