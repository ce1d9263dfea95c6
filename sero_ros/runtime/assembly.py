"""A RecoveryLoop and what it drives, built from policy_node's parameter values (by the names
the README lists): the agent from its checkpoint (or from the node's own save, to resume) set
up for retraining, the replay buffer, the learner thread and the loop. policy_node, learner_node
(``build_learner``) and the in-process side of ``sero bench ros`` build through here, so all
run the same thing.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from sero_ros.core.agent import ACTING_ONLY, Agent, load_for_task
from sero_ros.core.checkpoint import CheckpointHeader, unwritable
from sero_ros.core.detection import DetectionSettings, OodDetector
from sero_ros.core.methods import LearnerConfig, method_config
from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.online import OnlineLearner
from sero_ros.core.replay import ReplayBuffer
from sero_ros.resources import checkpoint_or_shipped
from sero_ros.runtime.episode_log import EpisodeLog
from sero_ros.runtime.recovery import RETRAINING_MODE, LoopSettings, RecoveryLoop, method_name
from sero_ros.runtime.remote import RemoteLearner
from sero_ros.tasks import get_task

LOOP_SETTINGS = tuple(field.name for field in fields(LoopSettings) if field.name != "episodic")
"""policy_node's parameters that are fields of LoopSettings under the same name: every field
but ``episodic``, which follows from ``reset_service``."""


def learner_config(values: Mapping[str, object]) -> LearnerConfig:
    """The retraining learner the values ask for (lambda, c, the criterion's epsilon, ...)."""
    return method_config(method_name(values["criterion"]), values["aux_coef"], values["upc_coef"],
                         batch_size=values["batch_size"], divergence=values["divergence"],
                         uncertainty_threshold=values["own_criterion_epsilon"],
                         bf16_matmuls=values["bf16_matmuls"])


def _load_agent(values: Mapping[str, object], replay: ReplayBuffer | None, save_path: Path | None,
                learning: bool = True) -> tuple[Agent, CheckpointHeader, str]:
    """The agent of the node's checkpoint, or of its own save to resume, its header, and where
    it came from (for the log); ``torch_threads`` and ``seed`` set first. ``learning=False``:
    loaded to act only (``Agent.load``)."""
    torch.set_num_threads(values["torch_threads"])
    torch.manual_seed(values["seed"])
    task_name = values["task"]
    if save_path is not None and (problem := unwritable(save_path)):
        # found now, not at the first save (with save_every_updates 0: at shutdown, all learned lost)
        raise ValueError(f"save_path {save_path} {problem}: the node could not save what it learns")
    if values["resume"] and save_path is not None and save_path.exists():
        agent, header = load_for_task(save_path, task_name, learning=learning, replay=replay,
                                      mc_samples=values.get("mc_samples"))
        held = f", {len(replay)} transitions" if replay is not None else ""
        source = f"{save_path} (resumed: {header.updates} updates{held})"
    else:
        checkpoint = checkpoint_or_shipped(values["checkpoint"], task_name)
        agent, header = load_for_task(checkpoint, task_name, learning=learning, mc_samples=values.get("mc_samples"))
        source = f"{checkpoint} ({header.method}, {header.training_steps} training steps)"
        if values["resume"]:   # asked to resume, and nothing to resume from: said, not silent
            source += f"; resume asked, but there is no save at {save_path} yet: started from the checkpoint"
    if learning and header.extra.get(ACTING_ONLY):
        source += "; it holds the acting policy only (saved beside a remote learner): the learner starts fresh"
    return agent, header, source


def build_learner(values: Mapping[str, object], save_path: Path | None = None, *,
                  on_learner_error: Callable[[str], None] | None = None,
                  periodic_save: Callable[[], None] | None = None,
                  on_save_error: Callable[[str], None] | None = None,
                  on_publish: Callable[[GaussianPolicy, int], None] | None = None) -> tuple[OnlineLearner, str]:
    """The learner of ``values`` (policy_node's or learner_node's parameters: the names they
    share) set up for retraining, its thread built, not started, and where its policy came
    from (for the log). ``save_path``: the node's own checkpoint, loaded instead when
    ``resume`` is set and it exists."""
    spec = get_task(values["task"]).spec
    for name in ("learning_starts", "random_steps"):
        if values[name] > values["replay_capacity"]:
            # The buffer never holds that many: no update would ever run (and random actions
            # never end).
            raise ValueError(f"{name} {values[name]} is more than replay_capacity {values['replay_capacity']}: "
                             "no update would ever run")
    replay = ReplayBuffer(spec.obs_size, spec.action_size, values["replay_capacity"])
    agent, _, source = _load_agent(values, replay, save_path)
    _begin_retraining(agent, values)
    online = OnlineLearner(
        # No update while the actions are random (the study's start): as offline, the first
        # comes with the first transition of the policy's own, number random_steps + 1.
        agent, replay, learning_starts=max(values["learning_starts"],
                                           values["random_steps"] + 1 if values["random_steps"] else 0),
        updates_per_step=values["updates_per_step"], publish_every=values["publish_every_updates"],
        seed=values["seed"], on_error=on_learner_error, save_every_updates=values["save_every_updates"],
        periodic_save=periodic_save, on_save_error=on_save_error, on_publish=on_publish,
        # In sync the learner is the loop's critical path and latency does not matter.
        nice=0 if values["sync_updates"] else values["learner_nice"])
    return online, source


def _begin_retraining(agent: Agent, values: Mapping[str, object]) -> None:
    config = learner_config(values)
    if agent.policy_org is None:
        # pi_org: a frozen copy of the trained policy; the learner starts fresh unless kept
        # (no learning happens in task mode, so this is the start of the first retraining).
        agent.begin_retraining(config, keep_learner_state=values["keep_learner_state"])
    else:
        agent.learner.set_config(**config.as_dict())  # a retrained checkpoint keeps its pi_org


def build_recovery(values: Mapping[str, object], detection: DetectionSettings, *, save_path: Path | None = None,
                   episodic: bool = True, episode_log: EpisodeLog | None = None,
                   on_switch: Callable[[str, str, str], None] | None = None,
                   on_learner_error: Callable[[str], None] | None = None,
                   periodic_save: Callable[[], None] | None = None,
                   on_save_error: Callable[[str], None] | None = None,
                   send_transition: Callable[[np.ndarray], None] | None = None,
                   info: Callable[[str], None] = lambda message: None,
                   warn: Callable[[str], None] = lambda message: None) -> tuple[RecoveryLoop, str]:
    """The loop of ``values`` (policy_node's parameters, every one of its table), in task mode
    unless ``initial_mode`` says retraining, and where its policy came from (for the log).

    ``learner: local``: its learner thread (``loop.online``, with the agent and the replay
    buffer) is built, not started. ``learner: remote``: ``loop.online`` is a RemoteLearner that
    hands each transition to ``send_transition`` (core.wire's layout) and takes weights from
    the transport. ``save_path``: the node's own checkpoint, loaded instead when ``resume`` is
    set and it exists."""
    if values["learner"] == "remote":
        if send_transition is None:
            raise ValueError("learner: remote needs send_transition, the transport to learner_node")
        # Loaded to act only: the learning state is learner_node's; pi_org for d^u stays here.
        agent, header, source = _load_agent(values, None, save_path, learning=False)
        if agent.policy_org is None:
            agent.freeze_policy_org()
        online = RemoteLearner(agent, send_transition, learner_config(values), updates=header.updates,
                               silence_s=values["learner_timeout_s"], updates_per_step=values["updates_per_step"],
                               warn=warn, on_error=on_learner_error)
    else:
        online, source = build_learner(values, save_path, on_learner_error=on_learner_error,
                                       periodic_save=periodic_save, on_save_error=on_save_error)
    task = get_task(values["task"])
    agent = online.agent
    settings = LoopSettings(episodic=episodic, **{name: values[name] for name in LOOP_SETTINGS})
    action_low, action_high = agent.spec.action_bounds()
    loop = RecoveryLoop(task, online, agent.uncertainty_estimator(), OodDetector(detection), settings,
                        action_low=action_low, action_high=action_high,
                        seed=values["seed"], episode_log=episode_log, on_switch=on_switch, info=info, warn=warn)
    if values["initial_mode"] == RETRAINING_MODE:
        loop.set_mode(RETRAINING_MODE, "initial_mode parameter")
    return loop, source
