"""MC-dropout uncertainty and the uncertainty distance d^u (docs/METHOD.md).

sigma_u(s) = unbiased variance of the encoder output of pi_org over N dropout passes;
u = sigma_u / sigma_max element-wise; d^u = sum_i w_i u_i with w_i = u_i / sum_j u_j,
clamped to [0, 1].
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from .methods import MC_SAMPLES
from .networks import GaussianPolicy


@torch.inference_mode()  # cheaper per op than no_grad: these tensors never meet autograd
def mc_dropout_variance(policy: GaussianPolicy, obs: torch.Tensor, n_samples: int = MC_SAMPLES,
                        generator: torch.Generator | None = None) -> torch.Tensor:
    """Unbiased variance over ``n_samples`` dropout passes of the policy's encoder output.

    ``obs`` is one state (obs_size,) or a batch (B, obs_size); the result has the same
    leading shape with the hidden size last. All samples run in one batched forward and
    the first linear layer, which precedes any dropout, is computed once.
    """
    if n_samples < 2:
        raise ValueError(f"n_samples must be >= 2 for an unbiased variance, got {n_samples}")
    single = obs.dim() == 1
    batch = obs.reshape(1, -1) if single else obs
    mask1, mask2 = policy.encoder.draw_masks((n_samples, batch.shape[0], policy.hidden_size), generator)
    features = policy.encoder.forward_masked(batch, mask1, mask2)
    # Written out, in place on the fresh features: Tensor.var takes several times longer
    # on these small CPU tensors, and each extra op costs microseconds per state.
    deviation = features.sub_(features.mean(dim=0))
    variance = deviation.square_().sum(dim=0).div_(n_samples - 1)
    return variance[0] if single else variance


_TINY = torch.finfo(torch.float32).tiny

SIGMA_MAX_FLOOR = 1e-12
"""sigma_max elements below this count as this: a unit that never varied in training
and varies now has an enormous u, which drives d^u to 1 (the equation's limit)."""


@torch.inference_mode()
def uncertainty_distance(variance: torch.Tensor, sigma_max: torch.Tensor, clamp: bool = True) -> torch.Tensor:
    """d^u in [0, 1] of a variance vector (H,) or a batch of them (B, H), variances >= 0.

    With u = variance / sigma_max and w_i = u_i / sum_j u_j, d^u = sum_i w_i u_i
    = sum_i u_i^2 / sum_j u_j; zero variance everywhere gives 0. ``clamp=False`` leaves
    out the clamp to 1 (how far beyond the trained range a state lies; for diagnostics).
    """
    if variance.shape[-1] != sigma_max.shape[-1]:
        raise ValueError(f"variance has {variance.shape[-1]} elements, sigma_max {sigma_max.shape[-1]}")
    normalised = variance / sigma_max.clamp_min(SIGMA_MAX_FLOOR)
    # The sum is 0 only when every u_i is, and then so is the numerator: the floor turns
    # that 0/0 into distance 0. clamp_min passes NaN through, so a NaN input stays NaN.
    total = normalised.sum(-1).clamp_min_(_TINY)
    distance = torch.linalg.vecdot(normalised, normalised) / total
    return distance.clamp_(0.0, 1.0) if clamp else distance


class SigmaMax:
    """Element-wise running maximum of the MC-dropout variance over visited states."""

    def __init__(self, hidden_size: int):
        self.value = torch.zeros(hidden_size)

    def update(self, variance: torch.Tensor) -> None:
        """Fold in one variance vector (H,) or a batch (B, H)."""
        batch_max = variance.reshape(-1, variance.shape[-1]).amax(dim=0)
        self.value = torch.maximum(self.value, batch_max)


def sigma_max_over(policy: GaussianPolicy, states: torch.Tensor, n_samples: int = MC_SAMPLES,
                   chunk_size: int = 1024) -> torch.Tensor:
    """sigma_max of ``policy``: the element-wise maximum MC-dropout variance over ``states``."""
    if len(states) == 0:
        raise ValueError("sigma_max needs at least one visited state")
    running = SigmaMax(policy.hidden_size)
    for start in range(0, len(states), chunk_size):
        running.update(mc_dropout_variance(policy, states[start:start + chunk_size], n_samples))
    return running.value


NONFINITE_DISTANCE = "d^u came out non-finite: taken as 1, the worst case"
"""What ``UncertaintyEstimator.state_distance`` reports of a non-finite d^u."""


class UncertaintyEstimator:
    """d^u of states under a frozen policy pi_org and a frozen sigma_max."""

    def __init__(self, policy_org: GaussianPolicy, sigma_max: torch.Tensor, n_samples: int = MC_SAMPLES,
                 generator: torch.Generator | None = None):
        if sigma_max.shape != (policy_org.hidden_size,):
            raise ValueError(f"sigma_max must have shape ({policy_org.hidden_size},), got {tuple(sigma_max.shape)}")
        self.policy_org = policy_org
        self.sigma_max = sigma_max
        self.n_samples = n_samples
        self.generator = generator
        """Where the dropout masks come from; None: torch's global generator."""
        self.nonfinite_distances = 0
        """States whose d^u came out non-finite and was taken as 1 (``state_distance``)."""

    def state_distance(self, obs: np.ndarray, on_nonfinite: Callable[[str], None] | None = None) -> float:
        """d^u of one observation as a float, for acting on it (``acting_distance``);
        ``on_nonfinite`` gets NONFINITE_DISTANCE when d^u came out non-finite (taken as 1)."""
        distance = float(self(torch.as_tensor(obs)))
        if on_nonfinite is not None and not math.isfinite(distance):
            on_nonfinite(NONFINITE_DISTANCE)
        return self.acting_distance(distance)

    def acting_distance(self, distance: float) -> float:
        """The d^u to act on and to store from a computed one, clamped or not: clamped to 1,
        and a non-finite d^u (which a finite but absurd observation can still give) counts
        as the worst case, 1, so a glitch never makes the robot look in-distribution;
        ``nonfinite_distances`` counts them."""
        if math.isfinite(distance):
            return min(distance, 1.0)
        self.nonfinite_distances += 1
        return 1.0

    def __call__(self, obs: torch.Tensor, clamp: bool = True) -> torch.Tensor:
        variance = mc_dropout_variance(self.policy_org, obs, self.n_samples, self.generator)
        return uncertainty_distance(variance, self.sigma_max, clamp)
