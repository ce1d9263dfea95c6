"""A policy node's side of a learner in another process (``learner: remote``), ROS-free.

``RemoteLearner`` answers the calls ``RecoveryLoop`` makes on ``core.online.OnlineLearner``
(``core.online.LoopLearner``), so the loop runs the same either way: it acts with the last good weights, sends each
transition through ``send`` (core.wire's layout) instead of storing it, and takes what the
learner sends back: progress (``on_progress``) and improved weights (``on_weights``, checked
before they are swapped in with one reference swap). The ROS transport is the policy node's
(nodes/learner_link.py); docs/DESIGN.md, "The learner over DDS", has the whole exchange.

- ``sync_updates`` (a lock-step simulation): ``behind`` is true while a sent transition is
  not yet acknowledged; the learner acknowledges once the updates owed for it have begun,
  so the loop keeps the study's one update per step across the two processes.
- A learner silent for ``silence_s`` (killed, unplugged, not started) never holds the loop:
  ``behind`` is then false, control goes on with the last good weights, and ``silent`` says so.
- A learner that reports its failure sets ``error`` and calls ``on_error`` as
  core.online.OnlineLearner does, so the loop ends retraining the same way.
"""
from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sero_ros.core.agent import Agent
from sero_ros.core.methods import LearnerConfig
from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.online import HOLD_LIMIT_S, OnlineStats
from sero_ros.core.rates import RateMeter
from sero_ros.core.wire import LearnerProgress, WireError, decode_weights, encode_transition


_LEARNER_FAILED = "learner_node's learner failed, it learns no more (see its log and /diagnostics)"


class RemoteLearner:
    """The learner seen from the policy: weights in, transitions out (module docstring)."""

    def __init__(self, agent: Agent, send: Callable[[np.ndarray], None], config: LearnerConfig, *,
                 updates: int = 0, silence_s: float = 5.0, updates_per_step: float = 1.0,
                 warn: Callable[[str], None] = lambda message: None,
                 on_error: Callable[[str], None] | None = None):
        self.agent = agent
        """Acts and holds pi_org and sigma_max (d^u stays local); loaded to act only, as it never learns."""
        self._config = config
        """This node's view of the learner's settings (learner_node has its own parameters)."""
        self._updates = updates
        """learner_node's update count, as last reported."""
        self._send = send
        self.silence_s = silence_s
        self._warn = warn
        self._on_error = on_error
        self._updates_per_step = updates_per_step
        # Two copies: new weights go into the spare, then one swap under _act_lock makes it the
        # acting one. A step acting meanwhile holds the lock, so the copy written next (the old
        # acting one) is never in use: no deep copy per publication (it cost the control
        # thread milliseconds of GIL at 125 Hz).
        self._acting = copy.deepcopy(agent.policy).requires_grad_(False)
        self._spare = copy.deepcopy(self._acting)
        self._act_lock = threading.Lock()
        self._last_obs: torch.Tensor | None = None   # new weights are tried on it (on_weights)
        self._version = 0
        self._enabled = False
        self._stopped = False
        self._cond = threading.Condition()
        self._sent = 0
        self._acknowledged = 0
        self._buffer_size = 0
        self._alpha = math.nan
        self._heard = time.monotonic()   # a learner gets silence_s to show up
        self._update_rate = RateMeter(updates)
        self.counts = dict(transitions_sent=0, weights_taken=0, weights_refused=0, progress_refused=0)
        self.last_refusal = ""
        self.error: str | None = None
        """Set while learner_node reports that its learner failed; None once it reports otherwise."""
        self._failure_reported = False   # on_error called for the failure reported now (again after enabling)

    # --- what RecoveryLoop calls ---------------------------------------------------------
    @property
    def acting_policy(self) -> GaussianPolicy:
        """The acting weights; unchanged until the swap after next (``act`` is always safe)."""
        return self._acting

    @property
    def policy_version(self) -> int:
        return self._version

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        observation = self._last_obs = torch.as_tensor(obs, dtype=torch.float32)
        with self._act_lock:
            return self._acting.act(observation, deterministic).numpy()

    def add_transition(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, task_reward: float,
                       terminated: bool, in_distribution: bool, uncertainty: float, next_uncertainty: float) -> None:
        """Send one transition (ValueError, nothing sent, for non-finite values: as the replay refuses them)."""
        values = encode_transition(self._sent + 1, obs, action, next_obs, task_reward, terminated,
                                   in_distribution, uncertainty, next_uncertainty)
        if not np.isfinite(values).all():
            raise ValueError("the transition holds non-finite values")
        with self._cond:   # counted first: its acknowledgement may come before send returns
            self._sent += 1
        self._send(values)
        self.counts["transitions_sent"] += 1

    @property
    def buffer_size(self) -> int:
        """The learner's buffer as last reported, plus what was sent since."""
        with self._cond:
            return self._buffer_size + self._unacknowledged()

    def _unacknowledged(self) -> int:
        return self._sent - self._acknowledged

    def silent(self) -> bool:
        """Nothing heard from the learner for ``silence_s``."""
        return time.monotonic() - self._heard > self.silence_s

    def behind(self) -> bool:
        with self._cond:
            return self._enabled and self._acknowledged < self._sent and not self.silent()

    def wait_until_caught_up(self, timeout_s: float = HOLD_LIMIT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._stopped or not self.behind(), timeout_s)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def set_enabled(self, enabled: bool) -> None:
        """Enabling reports a learner failure again: the loop forgot it when it switched to retraining."""
        with self._cond:
            self._enabled = enabled
            if enabled:
                self._failure_reported = False
            self._cond.notify_all()

    @property
    def updates_per_step(self) -> float:
        """This node's setting; the learning follows learner_node's own ``updates_per_step``."""
        return self._updates_per_step

    @updates_per_step.setter
    def updates_per_step(self, value: float) -> None:
        self._updates_per_step = value
        self._warn("learner: remote: updates_per_step changed here only; set learner_node's to change the "
                   "learning")

    @property
    def config(self) -> LearnerConfig:
        return self._config

    @property
    def updates(self) -> int:
        return self._updates

    def set_config(self, **changes) -> None:
        """ValueError (nothing changed) for invalid settings (pi_org, which UPC needs, is always set here)."""
        self._config = replace(self._config, **changes)
        self._warn(f"learner: remote: {', '.join(changes)} changed here (this node's view); the learning "
                   "follows learner_node's own parameters: set them there")

    def publish_now(self, wait: bool = False) -> None:
        """Nothing to do: the learner sends its weights every ``publish_every_updates``."""

    def start(self) -> None:
        self._heard = time.monotonic()

    def stop(self, timeout: float = 0.0) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    @property
    def saving(self) -> bool:
        return False

    def save(self, path: str | Path, method: str, extra: dict | None = None, include_replay: bool = True,
             quiescent: bool = False) -> Path:
        """The acting policy (with pi_org and sigma_max) as an acting-only checkpoint: the learning
        state and the replay buffer are learner_node's, in its own saves."""
        with self._act_lock:
            self.agent.policy.load_state_dict(self._acting.state_dict())
        return self.agent.save_acting(path, method, self._updates, self._config,
                                      extra={"learner": "remote", "policy_version": self._version, **(extra or {})})

    def stats(self) -> OnlineStats:
        updates = self._updates
        rate = self._update_rate.per_second(updates)
        with self._cond:
            return OnlineStats(enabled=self._enabled, updates=updates, online_updates=updates, updates_per_s=rate,
                               stored=self._sent, buffer_size=self._buffer_size + self._unacknowledged(),
                               update_to_data=math.nan, alpha=self._alpha, policy_version=self._version,
                               error=self.error)

    # --- what the transport calls (its own thread) ---------------------------------------
    def on_progress(self, progress: LearnerProgress) -> None:
        with self._cond:
            self._heard = time.monotonic()
            acknowledged = progress.acknowledged_sequence
            if acknowledged == 0:
                # The learner has taken nothing from this robot since it started (a restart):
                # nothing earlier is waited for.
                self._acknowledged = self._sent
            elif acknowledged <= self._sent:
                self._acknowledged = acknowledged
            # Above what was sent: a learner that served an earlier run of this node, and has
            # not taken this run's transitions yet; they are still waited for.
            self._buffer_size = progress.buffer_size
            self._alpha = progress.alpha
            self._updates = progress.updates
            report = progress.failed and not self._failure_reported
            self._failure_reported = progress.failed
            self.error = _LEARNER_FAILED if progress.failed else None
            self._cond.notify_all()
        if report and self._on_error is not None:
            self._on_error(_LEARNER_FAILED)

    def on_weights(self, payload: bytes) -> None:
        """Swap in the weights of ``payload``; WireError (counted, the acting policy kept) when
        they are not for this policy or do not act finite."""
        spare = self._spare
        try:
            tensors, header = decode_weights(payload, self._acting, self.agent.spec.task)
            with torch.no_grad():
                for name, tensor in spare.state_dict().items():
                    tensor.copy_(tensors[name])
            self._try_out(spare, header.policy_version)
        except WireError as error:
            self.counts["weights_refused"] += 1
            self.last_refusal = str(error)
            raise
        with self._act_lock:   # the control thread acts with the old weights or the new, never half
            self._spare, self._acting = self._acting, spare
        if header.policy_version < self._version:
            # Taken all the same: they are what the learner learns from now on.
            self._warn(f"learner_node restarted: acting on its weights of version {header.policy_version} "
                       f"(was {self._version})")
        self._version = header.policy_version
        self.counts["weights_taken"] += 1
        with self._cond:
            self._heard = time.monotonic()

    def _try_out(self, policy: GaussianPolicy, version: int) -> None:
        """WireError unless ``policy`` acts finite, deterministic and stochastic, on the zero
        observation and on the last one acted on: finite weights so large that float32
        products overflow (1e30) make every action NaN."""
        observations = {"the zero observation": torch.zeros(policy.obs_size)}
        if self._last_obs is not None:
            observations["the last observation acted on"] = self._last_obs
        for where, observation in observations.items():
            for deterministic in (True, False):
                action = policy.act(observation, deterministic)
                if not bool(torch.isfinite(action).all()):
                    raise WireError(f"weights of version {version} give the {'mean' if deterministic else 'sampled'} "
                                    f"action {action.tolist()} on {where}: not finite")
