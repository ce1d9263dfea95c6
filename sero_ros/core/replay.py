"""Replay buffer with preallocated arrays.

Besides the usual (s, a, s', done) it stores the ingredients of every method's reward
rather than one reward, so the same buffer serves SAC-env, SAC-zero and SeRO and a
change of lambda at run time applies to old transitions too: the raw task reward r^e,
whether s was in-distribution by the task's own predicate, and d^u(s) and d^u(s').
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Batch:
    obs: torch.Tensor
    """(B, obs_size): the states s."""
    action: torch.Tensor
    """(B, action_size): the actions taken in them."""
    next_obs: torch.Tensor
    """(B, obs_size): the states s' they led to."""
    task_reward: torch.Tensor
    """(B,): r^e of the step."""
    terminated: torch.Tensor
    """(B,): 1.0 when s' is terminal (no bootstrap); truncations are 0."""
    in_distribution: torch.Tensor
    """(B,): 1.0 when s is in-distribution by the task's predicate."""
    uncertainty: torch.Tensor
    """(B,): d^u(s)."""
    next_uncertainty: torch.Tensor
    """(B,): d^u(s')."""


_SCALAR_FIELDS = ("task_reward", "terminated", "in_distribution", "uncertainty", "next_uncertainty")


class ReplayBuffer:
    """Ring buffer of transitions; ``add`` overwrites the oldest once full."""

    def __init__(self, obs_size: int, action_size: int, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.obs_size = obs_size
        self.action_size = action_size
        self.capacity = capacity
        self.arrays: dict[str, np.ndarray] = {
            "obs": np.zeros((capacity, obs_size), np.float32),
            "action": np.zeros((capacity, action_size), np.float32),
            "next_obs": np.zeros((capacity, obs_size), np.float32),
            **{name: np.zeros(capacity, np.float32) for name in _SCALAR_FIELDS},
        }
        self.position = 0   # next slot to write
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, task_reward: float,
            terminated: bool, in_distribution: bool, uncertainty: float, next_uncertainty: float) -> None:
        """Store one transition. Rejects wrong sizes, values that are not finite as float32
        (what is stored: 1e39 is inf there) and a d^u outside [0, 1], before writing anything."""
        given = {
            "obs": obs, "action": action, "next_obs": next_obs, "task_reward": task_reward,
            "terminated": float(terminated), "in_distribution": float(in_distribution),
            "uncertainty": uncertainty, "next_uncertainty": next_uncertainty,
        }
        row = {}
        for name, value in given.items():
            with np.errstate(over="ignore", invalid="ignore"):   # an overflow is refused below
                stored = np.asarray(value, np.float32)
            expected = self.arrays[name].shape[1:]
            if stored.shape != expected:
                raise ValueError(f"replay: {name} has shape {stored.shape}, expected {expected}")
            if not np.all(np.isfinite(stored)):
                raise ValueError(f"replay: {name} is not finite as float32: {value}")
            row[name] = stored
        for name in ("uncertainty", "next_uncertainty"):
            if not 0.0 <= row[name] <= 1.0:
                raise ValueError(f"replay: {name} {given[name]} is not a d^u in [0, 1]")
        for name, value in row.items():
            self.arrays[name][self.position] = value
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """A uniform batch (with replacement) as float32 tensors."""
        if self.size == 0:
            raise ValueError("replay: cannot sample from an empty buffer")
        index = rng.integers(0, self.size, size=batch_size)
        return Batch(**{name: torch.from_numpy(array[index]) for name, array in self.arrays.items()})

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer in insertion order, oldest first."""
        order = np.arange(self.size) if self.size < self.capacity else \
            (np.arange(self.capacity) + self.position) % self.capacity
        return {name: array[order] for name, array in self.arrays.items()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Refill from ``state_dict`` output (keeps the newest ``capacity`` rows)."""
        sizes = {name: len(state[name]) for name in self.arrays}
        if len(set(sizes.values())) != 1:
            raise ValueError(f"replay: columns of different lengths: {sizes}")
        for name, array in self.arrays.items():
            if state[name].shape[1:] != array.shape[1:]:
                raise ValueError(f"replay: {name} rows have shape {state[name].shape[1:]}, expected {array.shape[1:]}")
            if not np.all(np.isfinite(state[name])):   # add() never stores one: a damaged file
                raise ValueError(f"replay: {name} holds non-finite values")
        count = min(next(iter(sizes.values())), self.capacity)
        for name, array in self.arrays.items():
            array[:count] = state[name][len(state[name]) - count:]
        self.size = count
        self.position = count % self.capacity
