"""Walker2d: a planar biped, in-distribution while its torso is upright at walking height."""
from __future__ import annotations

import numpy as np

from sero_ros.tasks.base import PlanarWalker, TaskSpec


class Walker2d(PlanarWalker):
    # Lying face down, from the study's OOD task.
    ood_qpos = np.array([-1.27287638, 0.10, 1.5740085, -0.122172944, 0.0, -0.7853975,
                         -0.122172944, 0.0, -0.7853975])
    spec = TaskSpec(
        name="walker2d",
        env_prefix="Walker2d",
        # The original model (the study's): walker2d_v5.xml changes the left foot's friction.
        model_file="walker2d.xml",
        frame_skip=4,
        dt=0.008,
        joint_names=("rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint",
                     "thigh_left_joint", "leg_left_joint", "foot_left_joint"),
        floating_base=False,
        obs_size=17,
        action_size=6,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        aux_coef=1.0,
        upc_coef=0.3,
    )

    def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
        height, angle = qpos[1], qpos[2]
        return bool(0.9 < height < 2.0 and -0.3 < angle < 0.3)
