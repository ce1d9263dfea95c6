"""MuJoCo simulation of the SeRO robots: the shared Simulation and the gymnasium envs.

Importing the package registers the ``SeRO/...-v0`` gymnasium ids.
"""
from __future__ import annotations

from sim_bridge.envs import ENV_IDS, VARIANTS, SeROEnv, env_id, make_env
from sim_bridge.simulation import BaseState, JointIndex, Simulation, model_path

__all__ = ["ENV_IDS", "VARIANTS", "BaseState", "JointIndex", "SeROEnv", "Simulation", "env_id",
           "make_env", "model_path"]
