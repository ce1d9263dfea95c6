"""The replay buffer: shapes, ring order, state round trip, rejection of bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sero_ros.core.replay import Batch, ReplayBuffer

OBS, ACT = 3, 2


def _row(i: int) -> dict:
    """Transition number i, every field recognisable from i."""
    return dict(obs=np.full(OBS, i, np.float32), action=np.full(ACT, -i, np.float32),
                next_obs=np.full(OBS, i + 0.5, np.float32), task_reward=float(i), terminated=i % 3 == 0,
                in_distribution=i % 2 == 0, uncertainty=i / 1000, next_uncertainty=(i + 1) / 1000)


def _filled(capacity: int, count: int) -> ReplayBuffer:
    replay = ReplayBuffer(OBS, ACT, capacity)
    for i in range(count):
        replay.add(**_row(i))
    return replay


def _snapshot(replay: ReplayBuffer) -> tuple:
    return replay.size, replay.position, {k: v.copy() for k, v in replay.arrays.items()}


def _same(a: tuple, b: tuple) -> bool:
    return a[:2] == b[:2] and all(np.array_equal(a[2][k], b[2][k]) for k in a[2])


def test_add_and_sample_shapes_and_types() -> None:
    replay = _filled(10, 4)
    assert len(replay) == 4
    batch = replay.sample(7, np.random.default_rng(0))
    assert isinstance(batch, Batch)
    assert batch.obs.shape == batch.next_obs.shape == (7, OBS) and batch.action.shape == (7, ACT)
    for name in ("task_reward", "terminated", "in_distribution", "uncertainty", "next_uncertainty"):
        assert getattr(batch, name).shape == (7,)
    for value in batch.__dict__.values():
        assert isinstance(value, torch.Tensor) and value.dtype == torch.float32
    # Every row sampled is one stored transition, its fields kept together.
    i = batch.obs[:, 0].round().long()
    assert set(i.tolist()) <= {0, 1, 2, 3}
    assert torch.equal(batch.action, -batch.obs[:, :ACT])
    assert torch.equal(batch.next_obs, batch.obs + 0.5)
    assert torch.equal(batch.task_reward, i.float())
    assert torch.equal(batch.terminated, (i % 3 == 0).float())
    assert torch.equal(batch.in_distribution, (i % 2 == 0).float())
    assert torch.allclose(batch.uncertainty, i / 1000) and torch.allclose(batch.next_uncertainty, (i + 1) / 1000)


def test_sampling_only_draws_filled_rows_and_covers_them() -> None:
    replay = _filled(100, 5)
    batch = replay.sample(2000, np.random.default_rng(1))
    counts = np.bincount(batch.obs[:, 0].numpy().astype(int), minlength=5)
    assert len(counts) == 5 and (counts > 300).all()   # uniform: 400 each expected
    a = replay.sample(16, np.random.default_rng(3))
    b = replay.sample(16, np.random.default_rng(3))
    assert torch.equal(a.obs, b.obs)


def test_sample_does_not_alias_the_buffer() -> None:
    replay = _filled(4, 4)
    batch = replay.sample(4, np.random.default_rng(0))
    batch.obs += 100
    assert replay.arrays["obs"].max() == 3


def test_empty_buffer_and_capacity() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(OBS, ACT, 3).sample(1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(OBS, ACT, 0)


def test_ring_overwrites_the_oldest() -> None:
    replay = _filled(4, 6)            # 0..5 into 4 slots: 4 and 5 overwrite 0 and 1
    assert len(replay) == 4 and replay.position == 2
    assert replay.arrays["obs"][:, 0].tolist() == [4, 5, 2, 3]
    state = replay.state_dict()
    assert state["obs"][:, 0].tolist() == [2, 3, 4, 5]   # oldest first
    assert state["task_reward"].tolist() == [2, 3, 4, 5]
    assert state["terminated"].tolist() == [0, 1, 0, 0]
    replay.add(**_row(6))
    assert replay.state_dict()["obs"][:, 0].tolist() == [3, 4, 5, 6]
    assert set(replay.sample(500, np.random.default_rng(0)).obs[:, 0].tolist()) == {3, 4, 5, 6}


@pytest.mark.parametrize("count", [0, 3, 5, 9])
def test_state_round_trip(count: int) -> None:
    """Round trip before, at and after wrapping: same contents in the same order, and the same future."""
    original = _filled(5, count)
    state = original.state_dict()
    assert all(len(v) == min(count, 5) for v in state.values())
    copy = ReplayBuffer(OBS, ACT, 5)
    copy.load_state_dict(state)
    assert len(copy) == len(original)
    for name, array in copy.state_dict().items():
        assert np.array_equal(array, state[name]) and array.dtype == np.float32
    # Both then evolve identically (the next add overwrites the same logical row).
    for i in range(100, 103):
        original.add(**_row(i))
        copy.add(**_row(i))
    for name, array in copy.state_dict().items():
        assert np.array_equal(array, original.state_dict()[name])


def test_load_into_a_smaller_buffer_keeps_the_newest() -> None:
    state = _filled(10, 8).state_dict()
    small = ReplayBuffer(OBS, ACT, 3)
    small.load_state_dict(state)
    assert len(small) == 3
    assert small.state_dict()["obs"][:, 0].tolist() == [5, 6, 7]
    small.add(**_row(8))
    assert small.state_dict()["obs"][:, 0].tolist() == [6, 7, 8]


def test_load_rejects_inconsistent_state() -> None:
    replay = _filled(5, 2)
    before = _snapshot(replay)
    ragged = _filled(5, 3).state_dict()
    ragged["action"] = ragged["action"][:2]
    with pytest.raises(ValueError, match="different lengths"):
        replay.load_state_dict(ragged)
    wrong_width = ReplayBuffer(OBS + 1, ACT, 5)
    wrong_width.add(**{**_row(0), "obs": np.zeros(OBS + 1), "next_obs": np.zeros(OBS + 1)})
    with pytest.raises(ValueError, match="obs rows have shape"):
        replay.load_state_dict(wrong_width.state_dict())
    assert _same(before, _snapshot(replay))


BAD_ROWS = {
    "short obs": dict(obs=np.zeros(OBS - 1)),
    "long action": dict(action=np.zeros(ACT + 1)),
    "matrix next_obs": dict(next_obs=np.zeros((1, OBS))),
    "NaN obs": dict(obs=np.array([0.0, np.nan, 0.0])),
    "inf action": dict(action=np.array([np.inf, 0.0])),
    "NaN next_obs": dict(next_obs=np.array([0.0, 0.0, np.nan])),
    "NaN reward": dict(task_reward=float("nan")),
    "inf reward": dict(task_reward=float("-inf")),
    "NaN d^u(s)": dict(uncertainty=float("nan")),
    "NaN d^u(s')": dict(next_uncertainty=float("nan")),
    "vector reward": dict(task_reward=np.zeros(2)),
    # finite as float64, inf as the float32 stored (once stored with only a RuntimeWarning)
    "float32-overflowing reward": dict(task_reward=1e39),
    "float32-overflowing obs": dict(obs=np.array([0.0, -1e39, 0.0])),
    "d^u(s) below 0": dict(uncertainty=-7.0),
    "d^u(s') above 1": dict(next_uncertainty=42.0),
}


@pytest.mark.parametrize("bad", sorted(BAD_ROWS))
@pytest.mark.parametrize("count", [2, 4])   # not full, and full (the next add would overwrite)
def test_bad_input_raises_and_leaves_the_buffer_unchanged(bad: str, count: int) -> None:
    replay = _filled(4, count)
    before = _snapshot(replay)
    with pytest.raises(ValueError, match="replay"):
        replay.add(**{**_row(99), **BAD_ROWS[bad]})
    assert _same(before, _snapshot(replay))
    replay.add(**_row(99))   # still usable
    assert replay.state_dict()["obs"][-1, 0] == 99
