"""``sero render``: an offscreen video (GIF) of one deterministic episode of a checkpoint.

Offscreen rendering needs ``MUJOCO_GL=egl`` (or osmesa) in the environment before MuJoCo is
imported; the ``sero`` command sets it by default.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from sero_ros.core.agent import Agent
from sero_ros.tasks import get_task


def render_episode(checkpoint: Path, task_name: str, variant: str, out: Path, steps: int = 300,
                   every: int = 2, width: int = 320, height: int = 240, seed: int = 0) -> dict:
    """Run the checkpoint's mean action for ``steps`` steps and save every ``every``-th frame.

    Returns the episode's return (the env's reward: OOD states score 0 in the OOD task),
    whether the robot was in-distribution at the end, and the frame count.
    """
    import imageio.v2 as imageio

    from sim_bridge.envs import make_env

    task = get_task(task_name)
    agent, _ = Agent.load(checkpoint, task_name, task.spec.obs_size, task.spec.action_size, learning=False)
    env = make_env(task_name, variant, render_mode="rgb_array", width=width, height=height)
    obs, info = env.reset(seed=seed)
    frames = [env.render()]
    total = 0.0
    for step in range(steps):
        obs, reward, terminated, truncated, info = env.step(agent.act(obs, deterministic=True))
        total += reward
        if step % every == every - 1:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_s = every * task.spec.dt
    imageio.mimsave(out, [np.asarray(f) for f in frames], duration=frame_s, loop=0)
    return {"out": str(out), "frames": len(frames), "return": total,
            "in_distribution_at_end": bool(info["in_distribution"])}
