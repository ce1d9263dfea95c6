"""An agent: the networks, the learner, sigma_max and pi_org of one robot, and their checkpoint.

The offline CLI and the online policy node both build this, so acting, d^u and what a
checkpoint holds have one definition.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sero_ros.tasks import get_task   # numpy only: the sizes of a registered robot

from .checkpoint import (CheckpointError, CheckpointHeader, check_finite, check_sizes, load_checkpoint,
                         load_module_state, module_tensors, save_checkpoint)
from .learner import Learner
from .methods import DROPOUT_P, HIDDEN_SIZE, MC_SAMPLES, LearnerConfig
from .networks import GaussianPolicy, TwinCritic
from .replay import ReplayBuffer
from .uncertainty import UncertaintyEstimator

ACTING_ONLY = "acting_only"
"""The header's extra field of a checkpoint with no learning state (``Agent.save_acting``)."""


@dataclass(frozen=True)
class AgentSpec:
    """Sizes of an agent's networks and its uncertainty estimate."""

    task: str
    obs_size: int
    action_size: int
    hidden_size: int = HIDDEN_SIZE
    dropout_p: float = DROPOUT_P
    mc_samples: int = MC_SAMPLES
    action_low: tuple[float, ...] = field(default=())
    action_high: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.mc_samples < 2:
            raise ValueError(f"mc_samples must be >= 2, got {self.mc_samples}")
        for name in ("action_low", "action_high"):
            bounds = getattr(self, name)
            if bounds and len(bounds) != self.action_size:
                raise ValueError(f"{name} has {len(bounds)} values, action_size is {self.action_size}")

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The policy's action range, per joint: the checkpoint's, or [-1, 1] where it names none."""
        low = self.action_low or (-1.0,) * self.action_size
        high = self.action_high or (1.0,) * self.action_size
        return np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)


class Agent:
    """Policy, twin critic and learner; sigma_max and pi_org once training has produced them.

    ``learning=False`` builds what acting and d^u need only (policy, pi_org, sigma_max): no
    critic and no learner. A process that only acts or measures (ood_monitor_node, ``sero
    eval``, calibrate, render) then never builds torch's optimiser, whose first use imports
    torch._dynamo: about 2.7 s of CPU at every start on a 2 GHz Xeon.
    """

    def __init__(self, spec: AgentSpec, config: LearnerConfig, sigma_max: torch.Tensor | None = None,
                 policy_org: GaussianPolicy | None = None, learning: bool = True):
        self.spec = spec
        low, high = spec.action_bounds()
        self.policy = GaussianPolicy(spec.obs_size, spec.action_size, spec.hidden_size, spec.dropout_p,
                                     torch.as_tensor(low, dtype=torch.float32),
                                     torch.as_tensor(high, dtype=torch.float32))
        self.sigma_max = sigma_max
        self.policy_org = policy_org
        self.critic: TwinCritic | None = None
        self._learner: Learner | None = None
        if learning:
            self.critic = TwinCritic(spec.obs_size, spec.action_size, spec.hidden_size)
            self._learner = Learner(self.policy, self.critic, config, policy_org)
        self.training_steps = 0

    @property
    def learner(self) -> Learner:
        if self._learner is None:
            raise RuntimeError("this agent was loaded to act only (learning=False): it has no critic or learner")
        return self._learner

    # -- acting -------------------------------------------------------------------------
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Action for one observation (float32 array)."""
        return self.policy.act(torch.as_tensor(obs, dtype=torch.float32), deterministic).numpy()

    def act_trained(self, obs: np.ndarray) -> np.ndarray:
        """The trained policy's (pi_org's, else the policy's) deterministic action: what acts
        when learned weights have gone bad."""
        policy = self.policy_org if self.policy_org is not None else self.policy
        return policy.act(torch.as_tensor(obs, dtype=torch.float32), True).numpy()

    # -- uncertainty --------------------------------------------------------------------
    def begin_retraining(self, config: LearnerConfig, keep_learner_state: bool = False) -> None:
        """Start the retraining phase: pi_org becomes a frozen copy of the current policy and
        the learner switches to ``config`` (a retraining method). An agent already retrained
        keeps its pi_org: sigma_max was measured on that policy's encoder, and d^u under
        another one is no distance the method defines (about 1 everywhere).

        By default only the actor carries over, as in the study (docs/METHOD.md, "How a
        phase starts"): a new critic and target critic, new optimisers, and log alpha
        from ``config.initial_alpha`` (alpha = 1). ``keep_learner_state`` keeps the trained
        critic, target, alpha and Adam state instead (an ablation)."""
        if self.policy_org is None:
            self.freeze_policy_org()
        if keep_learner_state:
            self.learner.policy_org = self.policy_org
            self.learner.set_config(**config.as_dict())
            return
        self.critic = TwinCritic(self.spec.obs_size, self.spec.action_size, self.spec.hidden_size)
        self._learner = Learner(self.policy, self.critic, config, self.policy_org)

    def freeze_policy_org(self) -> None:
        """pi_org becomes a frozen copy of the current policy: the reference of d^u from here on.
        All an agent loaded to act only needs to retrain when its learner is elsewhere."""
        if self.sigma_max is None:
            raise ValueError("the agent has no sigma_max: train it first (sero train) to get one")
        self.policy_org = copy.deepcopy(self.policy).requires_grad_(False)

    def uncertainty_estimator(self, generator: torch.Generator | None = None) -> UncertaintyEstimator:
        """d^u under pi_org (or the current policy before retraining) and sigma_max; dropout
        masks from ``generator`` (torch's global generator when None)."""
        if self.sigma_max is None:
            raise ValueError("the agent has no sigma_max: train it first (sero train) to get one")
        reference = self.policy_org if self.policy_org is not None else self.policy
        return UncertaintyEstimator(reference, self.sigma_max, self.spec.mc_samples, generator)

    # -- checkpoints --------------------------------------------------------------------
    def acting_tensors(self) -> dict[str, torch.Tensor]:
        """What acting and d^u need (policy, pi_org, sigma_max), as named tensors."""
        tensors = module_tensors(self.policy, "policy")
        if self.policy_org is not None:
            tensors.update(module_tensors(self.policy_org, "policy_org"))
        if self.sigma_max is not None:
            tensors["sigma_max"] = self.sigma_max
        return tensors

    def state_tensors(self, replay: ReplayBuffer | None = None) -> dict[str, torch.Tensor]:
        """Everything needed to carry on learning, as named tensors."""
        tensors = {
            **self.acting_tensors(),
            **module_tensors(self.critic, "critic"),
            **module_tensors(self.learner.target_critic, "target_critic"),
            "log_alpha": self.learner.log_alpha.detach().reshape(1),
        }
        for index, state in self.learner.optimizer.state_dict()["state"].items():
            for key, value in state.items():
                tensors[f"optimizer.{index}.{key}"] = torch.as_tensor(value).reshape(-1) if key == "step" else value
        if replay is not None:
            tensors.update({f"replay.{name}": torch.from_numpy(array)
                            for name, array in replay.state_dict().items()})
        return tensors

    def save(self, path: str | os.PathLike, method: str, replay: ReplayBuffer | None = None,
             extra: dict | None = None) -> Path:
        header = self._header(method, self.learner.updates, self.learner.config, extra or {})
        return save_checkpoint(path, header, self.state_tensors(replay))

    def save_acting(self, path: str | os.PathLike, method: str, updates: int, config: LearnerConfig,
                    extra: dict | None = None) -> Path:
        """Save what acting and d^u need only, for an agent whose learning state is kept
        elsewhere (a remote learner's): ``updates`` and ``config`` are that learner's. Marked
        ``acting_only`` in the header: a load for learning then starts a fresh learner, where a
        full checkpoint that lacks a critic is refused."""
        header = self._header(method, updates, config, {**(extra or {}), ACTING_ONLY: True})
        return save_checkpoint(path, header, self.acting_tensors())

    def _header(self, method: str, updates: int, config: LearnerConfig, extra: dict) -> CheckpointHeader:
        return CheckpointHeader(
            task=self.spec.task, obs_size=self.spec.obs_size, action_size=self.spec.action_size,
            hidden_size=self.spec.hidden_size, dropout_p=self.spec.dropout_p,
            mc_samples=self.spec.mc_samples, training_steps=self.training_steps,
            updates=updates, method=method, learner_config=config.as_dict(),
            extra={"action_low": list(self.spec.action_low), "action_high": list(self.spec.action_high), **extra},
        )

    @classmethod
    def load(cls, path: str | os.PathLike, task: str, obs_size: int, action_size: int,
             replay: ReplayBuffer | None = None, mc_samples: int | None = None,
             learning: bool = True) -> tuple["Agent", CheckpointHeader]:
        """Rebuild an agent from ``path`` for ``task``; sizes are checked before anything loads.

        ``replay`` is refilled from the checkpoint when it holds one. ``learning=False``: the
        policy, pi_org and sigma_max only (see the class). An ``acting_only`` checkpoint
        (``save_acting``) loaded for learning gets a fresh learner: no critic, alpha or
        optimiser state, 0 updates.
        """
        if replay is not None and not learning:
            raise ValueError("a replay buffer is only refilled for learning (learning=True)")
        header, tensors = load_checkpoint(path, task)
        check_sizes(path, header, obs_size, action_size)
        extra = header.extra
        spec = AgentSpec(task, obs_size, action_size, header.hidden_size, header.dropout_p,
                         mc_samples or header.mc_samples,
                         tuple(extra.get("action_low", ())), tuple(extra.get("action_high", ())))
        try:
            config = LearnerConfig(**header.learner_config)
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{path}: unreadable learner settings ({error})") from error
        sigma_max = tensors.get("sigma_max")
        if sigma_max is not None and sigma_max.shape != (spec.hidden_size,):
            raise CheckpointError(f"{path}: sigma_max has shape {tuple(sigma_max.shape)}, "
                                  f"expected ({spec.hidden_size},)")
        policy_org = None
        if any(name.startswith("policy_org.") for name in tensors):
            low, high = (torch.as_tensor(bound, dtype=torch.float32) for bound in spec.action_bounds())
            policy_org = GaussianPolicy(obs_size, action_size, spec.hidden_size, spec.dropout_p, low, high)
            load_module_state(policy_org, tensors, "policy_org", path)
            policy_org.requires_grad_(False)
        agent = cls(spec, config, sigma_max, policy_org, learning)
        agent.training_steps = header.training_steps
        if not learning or extra.get(ACTING_ONLY):
            load_module_state(agent.policy, tensors, "policy", path)
            agent._check_action_range(path)
            return agent, header
        agent.load_learning_state(tensors, path)
        agent._check_action_range(path)
        agent.learner.updates = header.updates
        if replay is not None and "replay.obs" in tensors:
            columns = {name[len("replay."):]: t.numpy() for name, t in tensors.items() if name.startswith("replay.")}
            try:
                replay.load_state_dict(columns)
            except (KeyError, ValueError) as error:
                raise CheckpointError(f"{path}: replay buffer does not fit ({error!r})") from error
        return agent, header

    def _check_action_range(self, path: str | os.PathLike) -> None:
        """CheckpointError unless the policies' stored action scale and offset (what they act
        with) are the header's action range (what actions are clipped and checked against)."""
        low, high = self.spec.action_bounds()
        scale, bias = (high - low) / 2.0, (high + low) / 2.0
        for name, policy in (("policy", self.policy), ("policy_org", self.policy_org)):
            if policy is None:
                continue
            if not (np.allclose(policy.action_scale.numpy(), scale, rtol=1e-6, atol=1e-6)
                    and np.allclose(policy.action_bias.numpy(), bias, rtol=1e-6, atol=1e-6)):
                stored_low = (policy.action_bias - policy.action_scale).tolist()
                stored_high = (policy.action_bias + policy.action_scale).tolist()
                raise CheckpointError(f"{path}: {name} acts in [{stored_low}, {stored_high}], the header's "
                                      f"action range is [{low.tolist()}, {high.tolist()}]")

    def load_learning_state(self, tensors: dict[str, torch.Tensor], path) -> None:
        """Policy, critic, target critic, alpha and optimiser state from ``tensors``, named as
        ``state_tensors`` names them; ``path`` names their source in errors."""
        check_finite(path, {name: t for name, t in tensors.items()
                            if name.startswith(("critic.", "target_critic.", "optimizer.")) or name == "log_alpha"},
                     "the learner had diverged when it was saved (its policy still loads to act: learning=False)")
        load_module_state(self.policy, tensors, "policy", path)
        load_module_state(self.critic, tensors, "critic", path)
        load_module_state(self.learner.target_critic, tensors, "target_critic", path)
        if "log_alpha" not in tensors or tensors["log_alpha"].numel() != 1:
            raise CheckpointError(f"{path}: log_alpha is missing or not one value")
        with torch.no_grad():
            self.learner.log_alpha.copy_(tensors["log_alpha"].reshape(()))
        self._load_optimizer(tensors, path)

    def _load_optimizer(self, tensors: dict[str, torch.Tensor], path) -> None:
        """Adam's moments, each checked against the parameter it belongs to (torch does not)."""
        parameters = [p for group in self.learner.optimizer.param_groups for p in group["params"]]
        found: dict[int, dict[str, torch.Tensor]] = {}
        for name, value in tensors.items():
            if not name.startswith("optimizer."):
                continue
            parts = name.split(".", 2)
            if len(parts) != 3 or not parts[1].isdigit() or int(parts[1]) >= len(parameters):
                raise CheckpointError(f"{path}: unexpected optimiser tensor '{name}'")
            found.setdefault(int(parts[1]), {})[parts[2]] = value
        if not found:
            return  # a policy-only checkpoint: the optimiser starts fresh
        state = {}
        for index, parameter in enumerate(parameters):
            entry = found.get(index, {})
            if set(entry) != {"step", "exp_avg", "exp_avg_sq"}:
                raise CheckpointError(f"{path}: optimiser state of parameter {index} has {sorted(entry)}, "
                                      "expected ['exp_avg', 'exp_avg_sq', 'step']")
            for key in ("exp_avg", "exp_avg_sq"):
                if entry[key].shape != parameter.shape:
                    raise CheckpointError(f"{path}: optimizer.{index}.{key} has shape {tuple(entry[key].shape)}, "
                                          f"its parameter {tuple(parameter.shape)}")
            if entry["step"].numel() != 1:
                raise CheckpointError(f"{path}: optimizer.{index}.step must hold one value")
            state[index] = {**entry, "step": entry["step"].reshape(())}
        optimizer_state = self.learner.optimizer.state_dict()
        optimizer_state["state"] = state
        self.learner.optimizer.load_state_dict(optimizer_state)


def load_for_task(path: str | os.PathLike, task_name: str, *, learning: bool = False,
                  replay: ReplayBuffer | None = None, mc_samples: int | None = None,
                  sigma_max_required: bool = True) -> tuple[Agent, CheckpointHeader]:
    """``Agent.load`` of ``path`` for the registered task ``task_name``, with its observation
    and action sizes (``sero_ros.tasks``). ``sigma_max_required``: a ``CheckpointError``
    unless the checkpoint holds sigma_max, which d^u needs and only the end of ``sero train``
    computes (a mid-training resume file has none)."""
    spec = get_task(task_name).spec
    agent, header = Agent.load(path, task_name, spec.obs_size, spec.action_size, replay=replay,
                               mc_samples=mc_samples, learning=learning)
    if sigma_max_required and agent.sigma_max is None:
        raise CheckpointError(f"{path}: checkpoint has no sigma_max, so it is no finished training checkpoint "
                              "(a mid-training resume.safetensors, for instance): use the final.safetensors "
                              "of `sero train`")
    return agent, header
