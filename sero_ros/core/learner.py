"""The SAC / SeRO learner: one update reads top to bottom like docs/METHOD.md.

Every method of the study is a setting of this one learner (``methods.METHODS``):

    reward r_t = r^e_t                          if s_t is in-distribution
               = -lambda * d^u(s_{t+1})          otherwise        (SeRO, its ablations)
    policy loss = E[ alpha log pi(a|s) - min_k Q_k(s,a)
                     + c (1 - d^u(s)) D(pi(.|s), pi_org(.|s)) ]   (UPC)

SAC-env uses r^e everywhere; SAC-zero uses 0 instead of the auxiliary reward; the
training phase is plain SAC (r^e, c = 0).
"""
from __future__ import annotations

import copy
import math
from dataclasses import replace

import torch
from .methods import Divergence, LearnerConfig
from .networks import GaussianPolicy, TwinCritic
from .replay import Batch


def in_distribution_mask(batch: Batch, config: LearnerConfig) -> torch.Tensor:
    """Which s_t count as in-distribution under the configured criterion."""
    if config.criterion == "own":
        return batch.uncertainty < config.uncertainty_threshold
    return batch.in_distribution > 0.5


def training_reward(batch: Batch, config: LearnerConfig) -> torch.Tensor:
    """The reward the critic learns from, per transition."""
    if config.reward == "task":
        return batch.task_reward
    if config.reward == "zero":
        ood_reward = torch.zeros_like(batch.task_reward)
    else:
        ood_reward = -config.aux_coef * batch.next_uncertainty
    return torch.where(in_distribution_mask(batch, config), batch.task_reward, ood_reward)


def gaussian_kl(mean: torch.Tensor, log_std: torch.Tensor, mean_org: torch.Tensor,
                log_std_org: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std) || N(mean_org, std_org)) of diagonal Gaussians, summed over dims.

    tanh squashing is a bijection, so this is also the KL of the squashed policies.
    """
    var, var_org = (2 * log_std).exp(), (2 * log_std_org).exp()
    return (log_std_org - log_std + (var + (mean - mean_org) ** 2) / (2 * var_org) - 0.5).sum(-1)


def upc_divergence(policy: GaussianPolicy, policy_org: GaussianPolicy, obs: torch.Tensor,
                   mean: torch.Tensor, log_std: torch.Tensor, kind: Divergence) -> torch.Tensor:
    """D(pi(.|s), pi_org(.|s)) per state; gradients flow into pi only."""
    with torch.no_grad():
        mean_org, log_std_org = policy_org.distribution(obs)
    if kind == "kl":
        return gaussian_kl(mean, log_std, mean_org, log_std_org)
    pre_tanh_org = mean_org + log_std_org.exp() * torch.randn_like(mean_org)
    return -policy.log_prob(pre_tanh_org, mean, log_std)


class Learner:
    """SAC with automatic entropy tuning, the SeRO reward and UPC.

    One update is one loss: critic, policy and temperature terms touch disjoint
    parameters (the policy term sees the critic as constants, the temperature term sees
    log pi as a constant), so their sum has one backward pass and one optimiser step.
    The policy term therefore uses the critic from before this step's critic update.
    ``policy_org`` (a frozen copy of the trained policy) is needed only when UPC is on.
    """

    def __init__(self, policy: GaussianPolicy, critic: TwinCritic, config: LearnerConfig,
                 policy_org: GaussianPolicy | None = None):
        if config.upc_coef > 0 and policy_org is None:
            raise ValueError("UPC (upc_coef > 0) needs the frozen trained policy pi_org")
        self.policy = policy
        self.critic = critic
        self.target_critic = copy.deepcopy(critic).requires_grad_(False)
        self.policy_org = policy_org.requires_grad_(False) if policy_org is not None else None
        self.config = config
        self.target_entropy = (-float(policy.action_size) if config.target_entropy is None
                               else config.target_entropy)
        self.log_alpha = torch.tensor(math.log(config.initial_alpha), requires_grad=True)
        self.optimizer = torch.optim.Adam([
            {"params": list(critic.parameters()), "lr": config.critic_lr},
            {"params": list(policy.parameters()), "lr": config.policy_lr},
            {"params": [self.log_alpha], "lr": config.alpha_lr},
        ], fused=True)
        self.updates = 0

    @property
    def alpha(self) -> float:
        return self.log_alpha.detach().exp().item()

    def set_config(self, **changes) -> None:
        """Change run-time settings (lambda, c, threshold, ...), validated as a whole."""
        config = replace(self.config, **changes)
        if config.upc_coef > 0 and self.policy_org is None:
            raise ValueError("UPC (upc_coef > 0) needs the frozen trained policy pi_org")
        self.config = config

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of critic, policy and temperature. Returns the losses."""
        cfg = self.config
        alpha = self.log_alpha.detach().exp()
        reward = training_reward(batch, cfg)
        # bf16_matmuls: the forward passes' hidden products in bfloat16, all else float32.
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16_matmuls):
            critic_loss = self.critic_loss(batch, reward, alpha)
            policy_loss, alpha_loss, divergence = self.policy_and_alpha_losses(batch, alpha)

        self.optimizer.zero_grad(set_to_none=True)
        (critic_loss + policy_loss + alpha_loss).backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target_critic.parameters()), list(self.critic.parameters()), cfg.tau)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item(), "policy_loss": policy_loss.item(),
            "alpha_loss": alpha_loss.item(), "alpha": alpha.item(),
            "upc_divergence": divergence.mean().item() if divergence is not None else 0.0,
            "reward_mean": reward.mean().item(),
        }

    def critic_loss(self, batch: Batch, reward: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """Twin-critic TD loss against the soft Bellman target of the target critic; a
        truncation bootstraps, only a termination cuts the target."""
        cfg = self.config
        with torch.no_grad():
            next_action, next_log_prob, *_ = self.policy.sample(batch.next_obs)
            next_q = self.target_critic(batch.next_obs, next_action).min(dim=0).values
            q_target = reward + cfg.gamma * (1.0 - batch.terminated) * (next_q - alpha * next_log_prob)
        q = self.critic(batch.obs, batch.action)
        return (q - q_target).square().mean(dim=1).sum()

    def policy_and_alpha_losses(self, batch: Batch, alpha: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The policy loss (maximise min Q + entropy, held near pi_org where the state is
        familiar: UPC), the temperature loss (entropy near its target) and the UPC divergence
        per state (None without UPC)."""
        cfg = self.config
        action, log_prob, _, mean, log_std = self.policy.sample(batch.obs)
        q_pi = self.critic(batch.obs, action, frozen=True).min(dim=0).values
        policy_loss_per_state = alpha * log_prob - q_pi
        divergence = None
        if cfg.upc_coef > 0:
            divergence = upc_divergence(self.policy, self.policy_org, batch.obs, mean, log_std, cfg.divergence)
            policy_loss_per_state = policy_loss_per_state + cfg.upc_coef * (1.0 - batch.uncertainty) * divergence
        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        return policy_loss_per_state.mean(), alpha_loss, divergence
