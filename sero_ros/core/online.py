"""Online learning beside a control loop: replay buffer + learner in a thread + weight publishing.

The policy node (and any other online loop) owns one ``OnlineLearner``. Its contract:

- The control thread calls ``add_transition`` (cheap: one row under a short lock) and acts
  with ``acting_policy``: a *copy* of the learning policy that the learner never touches.
  The learner publishes a fresh copy every ``publish_every`` updates by swapping one
  reference, so the control path never waits for an update and never sees weights that
  are half written.
- The learner thread runs SAC/SeRO updates (``Learner.update``) while ``enabled``, at most
  ``updates_per_step`` updates per stored transition (the study's 1 update per env step).
  When it cannot keep up, updates fall behind (see ``stats().update_to_data``); the
  control loop is never slowed down. When transitions stop coming (stale input, task
  mode), the learner runs out of credit within ``max_backlog`` updates and waits.
- An exception in an update (or non-finite losses or weights) stops learning and is
  reported in ``error``; the acting policy stays the last good copy. Re-enabling after a
  failure restores the whole learning state (policy, critic, target, alpha, optimiser) as
  it was at that copy's publication, and tries again.
- The learner thread runs ``nice`` levels below the rest of the process (Linux), so on a
  busy CPU the control thread is scheduled first.
- ``behind()`` / ``wait_until_caught_up``: a loop that wants exactly ``updates_per_step`` (a
  lock-step simulation) waits before its next step until the learner has taken every update
  owed; the last one may still be running, so that update overlaps the loop's next step.
  Failure, disabling and stopping end the wait too. ``wait_until_idle`` also waits for that
  last one (for whoever counts the updates of a stretch of steps).
- ``save`` writes the full learning state (networks, optimiser, alpha, replay buffer,
  counters, sigma_max, pi_org) atomically between two updates. It pauses the learner,
  never the control thread: the replay buffer is snapshotted without holding its lock
  for the copy (a lock-step loop that waits for the updates owed waits through the pause,
  as for any update, up to ``HOLD_LIMIT_S``). After a failed update it refuses (the file keeps the last good state).
- ``on_publish(policy, version)`` (a callback) gets each publication, in the learner thread
  (learner_node sends the weights to its policy nodes from there).
- ``periodic_save`` (a callback, every ``save_every_updates`` updates) runs in the learner
  thread between two updates. Its failure (disk full, no permission) is no learner
  failure: it goes to ``on_save_error`` and learning goes on.

``LoopLearner`` lists what the recovery loop uses of it; runtime.remote.RemoteLearner, the
policy's side of a learner in another process, provides the same.

ROS-free: torch and numpy only.
"""
from __future__ import annotations

import copy
import math
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from .agent import Agent
from .checkpoint import non_finite_names
from .methods import BATCH_SIZE, LearnerConfig
from .networks import GaussianPolicy
from .rates import RateMeter
from .replay import ReplayBuffer


@dataclass(frozen=True)
class OnlineStats:
    """A consistent view of the learner for diagnostics."""

    enabled: bool
    updates: int
    """Gradient updates of the learner (including those of the loaded checkpoint)."""
    online_updates: int
    """Updates done by this OnlineLearner."""
    updates_per_s: float
    """Since the previous ``stats()`` call."""
    stored: int
    """Transitions added by this OnlineLearner."""
    buffer_size: int
    update_to_data: float
    """online_updates / transitions stored since learning started (1.0 in the study)."""
    alpha: float
    policy_version: int
    """How many times improved weights were published to the acting policy."""
    losses: dict[str, float] = field(default_factory=dict)
    """The last update's losses by name."""
    error: str | None = None
    """Why learning stopped (an update failed); None while it works."""
    saving: bool = False
    """A save is in progress."""

    def as_values(self) -> dict[str, object]:
        """The learner's figures as /diagnostics reports them (rounded), by key."""
        return {
            "updates": self.updates, "online_updates": self.online_updates,
            "updates_per_s": round(self.updates_per_s, 3), "update_to_data": round(self.update_to_data, 4),
            "buffer_size": self.buffer_size, "alpha": round(self.alpha, 6), "policy_version": self.policy_version,
            **{name: round(value, 6) for name, value in self.losses.items()},
            "saving": self.saving, "last_error": self.error or "",
        }


class _ReplaySnapshot:
    """A consistent copy of a replay buffer's contents, in the shape ``Agent.save`` wants."""

    def __init__(self, state: dict[str, np.ndarray]):
        self._state = state

    def __len__(self) -> int:
        return len(next(iter(self._state.values())))

    def state_dict(self) -> dict[str, np.ndarray]:
        return self._state


def _frozen_copy(policy: GaussianPolicy) -> GaussianPolicy:
    clone = copy.deepcopy(policy)
    for parameter in clone.parameters():
        parameter.grad = None
        parameter.requires_grad_(False)
    return clone


def _learning_state_copy(agent: Agent) -> dict[str, torch.Tensor]:
    """A copy of everything an update changes (``Agent.state_tensors`` without the replay)."""
    return {name: tensor.detach().clone() for name, tensor in agent.state_tensors().items()}


HOLD_LIMIT_S = 1.0
"""How long a lock-step loop waits for the learner at most (``wait_until_caught_up``): a
periodic save of a full buffer pauses it for 1-2 s; the step then goes on anyway."""


class LearnerFailure(RuntimeError):
    """An update produced non-finite losses or weights."""


def _detail(error: Exception) -> str:
    """``Type: message`` of an exception, for logs and diagnostics."""
    return "".join(traceback.format_exception_only(type(error), error)).strip()


class LoopLearner(Protocol):
    """What a recovery loop (runtime.recovery.RecoveryLoop), its node and its saves
    (runtime.saves.CheckpointSaves) use of a learner: ``OnlineLearner`` here, or
    runtime.remote.RemoteLearner beside a learner in another process. Annotations only."""

    agent: Agent
    """Acts as the trained policy when learned weights go bad; holds pi_org and sigma_max."""
    updates_per_step: float

    @property
    def acting_policy(self) -> GaussianPolicy: ...
    @property
    def policy_version(self) -> int: ...
    @property
    def config(self) -> LearnerConfig: ...
    @property
    def updates(self) -> int: ...
    @property
    def buffer_size(self) -> int: ...
    @property
    def error(self) -> str | None: ...
    @property
    def enabled(self) -> bool: ...
    @property
    def saving(self) -> bool: ...

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray: ...
    def add_transition(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, task_reward: float,
                       terminated: bool, in_distribution: bool, uncertainty: float,
                       next_uncertainty: float) -> None: ...
    def behind(self) -> bool: ...
    def wait_until_caught_up(self, timeout_s: float = ...) -> bool: ...
    def set_enabled(self, enabled: bool) -> None: ...
    def set_config(self, **changes: object) -> None: ...
    def publish_now(self, wait: bool = False) -> None: ...
    def start(self) -> None: ...
    def stop(self, timeout: float = ...) -> None: ...
    def stats(self) -> OnlineStats: ...
    def save(self, path: str | Path, method: str, extra: dict | None = None, include_replay: bool = True,
             quiescent: bool = False) -> Path: ...


class OnlineLearner:
    """Thread-safe replay buffer + learner thread + atomic weight publishing (module docstring)."""

    def __init__(self, agent: Agent, replay: ReplayBuffer, *, learning_starts: int = BATCH_SIZE,
                 updates_per_step: float = 1.0, publish_every: int = 10, max_backlog: float = 10.0,
                 seed: int = 0, on_error: Callable[[str], None] | None = None,
                 save_every_updates: int = 0, nice: int = 10,
                 periodic_save: Callable[[], object] | None = None,
                 on_save_error: Callable[[str], None] | None = None,
                 on_publish: Callable[[GaussianPolicy, int], None] | None = None):
        if learning_starts < 1:
            raise ValueError(f"learning_starts must be >= 1, got {learning_starts}")
        if updates_per_step <= 0:
            raise ValueError(f"updates_per_step must be > 0, got {updates_per_step}")
        if publish_every < 1:
            raise ValueError(f"publish_every must be >= 1, got {publish_every}")
        if max_backlog < 1:
            raise ValueError(f"max_backlog must be >= 1, got {max_backlog}")
        if periodic_save is not None and on_save_error is None:
            raise ValueError("periodic_save needs on_save_error, which reports its failures")
        self.agent = agent
        self.replay = replay
        self.learning_starts = learning_starts
        self.updates_per_step = float(updates_per_step)
        self.publish_every = publish_every
        self.max_backlog = float(max_backlog)
        self.save_every_updates = save_every_updates
        self.nice = nice
        self._periodic_save = periodic_save
        self._on_save_error = on_save_error
        self._on_error = on_error
        self._on_publish = on_publish
        self._rng = np.random.default_rng(seed)

        self._acting = _frozen_copy(agent.policy)
        # What re-enabling after a failure goes back to: the state of the last publication.
        self._last_good = _learning_state_copy(agent)
        self._version = 0
        # _replay_lock: rows of the buffer (held for one add or one sample).
        # _learn_lock: the learner's networks and optimiser (held for one update or a save).
        # _cond: the learner's scheduling state (enabled, credit, stop).
        self._replay_lock = threading.Lock()
        self._learn_lock = threading.Lock()
        self._cond = threading.Condition()
        self._enabled = False
        self._stop = False
        self._credit = 0.0
        self._stored = 0
        self._replay_adds = 0       # rows written into the buffer (under _replay_lock)
        self._stored_learning = 0   # transitions stored while learning was possible
        self._online_updates = 0
        self._updating = False      # an update taken from the credit is running
        self._losses: dict[str, float] = {}
        self._error: str | None = None
        self._pause_requests = 0    # saves waiting for the learner to step aside
        self._publish_requested = False
        self._update_rate = RateMeter()
        self._thread: threading.Thread | None = None

    # -- the control thread's side ------------------------------------------------------
    @property
    def acting_policy(self) -> GaussianPolicy:
        """The latest published weights. Never modified after publication: use freely."""
        return self._acting

    @property
    def policy_version(self) -> int:
        return self._version

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """An action of the acting policy for one observation."""
        return self._acting.act(torch.as_tensor(obs, dtype=torch.float32), deterministic).numpy()

    def add_transition(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                       task_reward: float, terminated: bool, in_distribution: bool,
                       uncertainty: float, next_uncertainty: float) -> None:
        """Store one transition (ValueError, nothing stored, for bad sizes or values)."""
        with self._replay_lock:
            self.replay.add(obs, action, next_obs, task_reward, terminated, in_distribution,
                            uncertainty, next_uncertainty)
            self._replay_adds += 1
            size = len(self.replay)
        with self._cond:
            self._stored += 1
            if self._enabled and self._error is None and size >= self.learning_starts:
                self._stored_learning += 1
                self._credit = min(self._credit + self.updates_per_step, self.max_backlog)
                self._cond.notify_all()

    @property
    def buffer_size(self) -> int:
        """Transitions in the replay buffer."""
        return len(self.replay)

    def behind(self) -> bool:
        """True while updates are owed for the transitions stored so far (one being done is
        not), also while a save pauses the learner: they are still owed."""
        return self._owed()

    def wait_until_caught_up(self, timeout_s: float = HOLD_LIMIT_S) -> bool:
        """Block (GIL released) until no update is owed or the thread stops: True, or False
        after ``timeout_s``."""
        with self._cond:
            return self._cond.wait_for(lambda: self._stop or not self._owed(), timeout_s)

    def wait_until_idle(self, timeout_s: float) -> bool:
        """Block until no update is owed and none is running (or the thread stops): True, or
        False after ``timeout_s``. Updates counted after it include the last one taken."""
        with self._cond:
            return self._cond.wait_for(lambda: self._stop or not (self._owed() or self._updating), timeout_s)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def set_enabled(self, enabled: bool) -> None:
        """Learn (retraining) or not (task mode). Re-enabling clears a previous failure."""
        with self._cond:
            if enabled and not self._enabled and self._error is not None:
                self._recover()
            self._enabled = enabled
            if not enabled:
                self._credit = 0.0
            self._cond.notify_all()

    @property
    def config(self) -> LearnerConfig:
        """The learner's settings now."""
        return self.agent.learner.config

    @property
    def updates(self) -> int:
        """Updates done so far (of the checkpoint's learner, counted on)."""
        return self.agent.learner.updates

    def set_config(self, **changes) -> None:
        """Change learner settings (lambda, c, threshold, criterion) at run time.

        ``Learner.update`` reads its config once per update, so the new settings apply
        from the next update on; ValueError (nothing changed) for invalid settings.
        """
        self.agent.learner.set_config(**changes)

    @property
    def error(self) -> str | None:
        return self._error

    # -- thread -------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the learner thread is already running")
        self._thread = threading.Thread(target=self._run, name="sero-learner", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the learner thread after its current update."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _lower_priority(self) -> None:
        # Linux schedules threads as tasks of their own: this nices the learner thread only.
        # Under CPU contention the control thread then runs first (measured on 2 busy cores:
        # control p99 from 29-280 ms down to 11 ms, the same updates/s).
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           min(19, os.getpriority(os.PRIO_PROCESS, 0) + self.nice))
        except (AttributeError, OSError):
            pass  # not Linux, or not allowed: run at the process's priority

    def _owed(self) -> bool:
        return (self._enabled and self._error is None and self._credit >= 1.0
                and len(self.replay) >= self.learning_starts)

    def _ready(self) -> bool:
        """An update is owed and no save pauses the learner."""
        return self._owed() and self._pause_requests == 0

    def _run(self) -> None:
        if self.nice:
            self._lower_priority()
        # Python locks are not fair: a thread that releases a lock and takes it again at once
        # can starve a waiter. So others never queue for _learn_lock behind this loop: a save
        # asks it to pause (_pause_requests), a publication is done here on request.
        while True:
            with self._cond:
                while not (self._stop or self._publish_requested or self._ready()):
                    self._cond.wait(timeout=0.5)
                if self._stop:
                    return
                publish, self._publish_requested = self._publish_requested, False
                update = self._ready()
                if update:
                    self._credit -= 1.0
                    self._updating = True
                    if not self._owed():
                        self._cond.notify_all()   # a loop waiting in wait_until_caught_up goes on
            try:
                if publish:
                    with self._learn_lock:
                        if self._error is None:
                            self._publish()
                if update:
                    self._update_once()
            except Exception as error:  # noqa: BLE001 - any failure stops learning, not control
                self._fail(error)
            if update:
                with self._cond:
                    self._updating = False
                    self._cond.notify_all()   # a wait_until_idle goes on

    def _update_once(self) -> dict[str, float]:
        """One update: the thread's body."""
        batch_size = self.agent.learner.config.batch_size
        with self._replay_lock:
            batch = self.replay.sample(batch_size, self._rng)
        with self._learn_lock:
            losses = self.agent.learner.update(batch)
            bad = [name for name, value in losses.items() if not math.isfinite(value)]
            if bad:
                raise LearnerFailure(f"non-finite losses after update {self.agent.learner.updates}: "
                                     + ", ".join(f"{name}={losses[name]}" for name in bad))
            self._online_updates += 1
            self._losses = losses
            if self._online_updates % self.publish_every == 0:
                self._publish()
            due = bool(self.save_every_updates) and self._online_updates % self.save_every_updates == 0
        if due and self._periodic_save is not None:
            try:
                self._periodic_save()   # in the learner thread, between two updates
            except Exception as error:  # noqa: BLE001 - a failed save is no learner failure
                self._on_save_error(_detail(error))
        return losses

    def _publish(self) -> None:
        state = _learning_state_copy(self.agent)
        bad = non_finite_names(state)
        if bad:
            raise LearnerFailure(f"non-finite values after update {self.agent.learner.updates} in "
                                 + ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else ""))
        self._last_good = state
        self._acting = _frozen_copy(self.agent.policy)   # one reference swap: atomic for the control thread
        self._version += 1
        if self._on_publish is not None:
            self._on_publish(self._acting, self._version)   # e.g. learner_node sends them out

    def publish_now(self, wait: bool = False) -> None:
        """Have the learner publish its current weights (e.g. when retraining ends) after the
        update in progress; never blocks unless ``wait`` (or the thread is not running)."""
        if self._thread is None:
            with self._learn_lock:
                if self._error is None:
                    self._publish()
            return
        version = self._version
        with self._cond:
            self._publish_requested = True
            self._cond.notify_all()
        while wait and self._version == version and self._error is None and self._thread is not None:
            time.sleep(0.001)

    def _fail(self, error: Exception) -> None:
        detail = _detail(error)
        with self._cond:
            self._error = detail
            self._credit = 0.0
            self._cond.notify_all()
        if self._on_error is not None:
            self._on_error(detail)

    def _recover(self) -> None:
        # Called with _cond held: the learner thread is waiting, not updating. The failed
        # update may have damaged the critic and the optimiser too: all goes back.
        with self._learn_lock:
            # Copies: the optimiser would otherwise take the snapshot's tensors as its own.
            self.agent.load_learning_state({name: tensor.clone() for name, tensor in self._last_good.items()},
                                           "the last good learning state")
        self._error = None

    # -- saving -------------------------------------------------------------------------
    def _replay_snapshot(self) -> _ReplaySnapshot:
        """The buffer's contents without holding its lock for the long copy: copy the filled
        rows, then fetch under the lock the rows written meanwhile, so the result is the
        buffer at one instant while the control thread goes on adding.

        One copy of the rows, patched in place, and (once the ring is full) one contiguous
        concatenation into oldest-first order: a full 1e6-row HalfCheetah buffer in about
        0.3 s (the earlier fancy-indexed reorder took 2 s, most of a shutdown's save).
        """
        replay = self.replay
        with self._replay_lock:
            start_adds, start_position, start_size = self._replay_adds, replay.position, replay.size
        arrays = {name: array[:start_size].copy() for name, array in replay.arrays.items()}
        with self._replay_lock:
            written = min(self._replay_adds - start_adds, replay.capacity)
            rows = (start_position + np.arange(written)) % replay.capacity
            fresh = {name: array[rows] for name, array in replay.arrays.items()}
            position, size = replay.position, replay.size
        for name, array in arrays.items():
            if size > start_size:   # the ring grew meanwhile (not full yet)
                grown = np.empty((size, *array.shape[1:]), array.dtype)
                grown[:start_size] = array
                arrays[name] = array = grown
            array[rows] = fresh[name]
            if size == replay.capacity and position:
                arrays[name] = np.concatenate((array[position:], array[:position]))
        return _ReplaySnapshot(arrays)

    def _replay_in_order(self) -> _ReplaySnapshot:
        """The buffer oldest first, as views of its own rows where it has not wrapped."""
        replay = self.replay
        with self._replay_lock:
            position, size = replay.position, replay.size
            if size < replay.capacity or position == 0:
                return _ReplaySnapshot({name: array[:size] for name, array in replay.arrays.items()})
            return _ReplaySnapshot({name: np.concatenate((array[position:], array[:position]))
                                    for name, array in replay.arrays.items()})

    @property
    def saving(self) -> bool:
        """True while a ``save`` (from any thread) is in progress."""
        return self._pause_requests > 0

    def save(self, path: str | Path, method: str, extra: dict | None = None,
             include_replay: bool = True, quiescent: bool = False) -> Path:
        """Atomic checkpoint of the whole learning state between two updates (blocks the caller).

        Refused (``LearnerFailure``, nothing written) after a failed update: the networks and
        optimiser then hold that update's damage, and the file at ``path`` stays the last good
        save. Re-enabling learning (``set_enabled``) clears the failure. ``quiescent``: the
        caller guarantees that no transition is added meanwhile (shutdown, the control loop
        stopped), so the buffer is written from its own rows without a snapshot copy.
        """
        with self._cond:
            if self._error is not None:
                raise LearnerFailure(f"not saved: the learner failed ({self._error}); "
                                     f"{path} keeps the last good state")
            self._pause_requests += 1
        try:
            with self._learn_lock:
                # Again, now that no update runs: the one this save waited for may have failed
                # (its failure is set just after it lets go of the lock), or left non-finite
                # weights behind finite losses (they are computed before the optimiser's step).
                bad = non_finite_names(self.agent.state_tensors())
                failure = self._error
                if failure is None and not bad:
                    return self._save_locked(path, method, extra, include_replay, quiescent)
        finally:
            with self._cond:
                self._pause_requests -= 1
                self._cond.notify_all()
        if failure is None:   # found here first: learning stops as after a failed update
            failure = f"non-finite values in {', '.join(bad[:5])}"
            self._fail(LearnerFailure(failure))
        raise LearnerFailure(f"not saved: the learner failed ({failure}); {path} keeps the last good state")

    def _save_locked(self, path: str | Path, method: str, extra: dict | None,
                     include_replay: bool, quiescent: bool = False) -> Path:
        snapshot = None
        if include_replay:
            snapshot = self._replay_in_order() if quiescent else self._replay_snapshot()
        extra = {"online_updates": self._online_updates, "stored_transitions": self._stored,
                 **(extra or {})}
        return self.agent.save(path, method, snapshot, extra=extra)

    # -- diagnostics --------------------------------------------------------------------
    def stats(self) -> OnlineStats:
        """A consistent view for diagnostics; ``updates_per_s`` is the rate since the previous call."""
        with self._cond:
            rate = self._update_rate.per_second(self._online_updates)
            return OnlineStats(
                enabled=self._enabled, updates=self.agent.learner.updates,
                online_updates=self._online_updates, updates_per_s=rate, stored=self._stored,
                buffer_size=len(self.replay),
                update_to_data=self._online_updates / self._stored_learning if self._stored_learning else 0.0,
                alpha=self.agent.learner.alpha, policy_version=self._version, losses=dict(self._losses),
                error=self._error, saving=self.saving)
