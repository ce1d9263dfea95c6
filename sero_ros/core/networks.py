"""Policy and critic networks of SeRO (docs/METHOD.md, "Networks").

The policy's encoder has dropout that stays active when acting and learning: its
MC-dropout variance is what the uncertainty distance is built on.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .methods import DROPOUT_P, HIDDEN_SIZE

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


_MASK_LEVELS = 1 << 16


def keep_mask(shape: tuple[int, ...], keep_prob: float,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """Dropout keep-mask already divided by the keep probability (inverted dropout).

    Four 16-bit draws are cut from each 64-bit random integer: on the CPU this is about
    4x faster than ``torch.bernoulli``, which made dropout a sixth of an update's time.
    The keep probability is quantised to 1/65536; the scale uses the quantised value, so
    the mask still has mean exactly 1.
    """
    count = math.prod(shape)
    words = torch.randint(-(1 << 63), (1 << 63) - 1, ((count + 3) // 4,), dtype=torch.int64,
                          generator=generator)
    levels = round(keep_prob * _MASK_LEVELS)
    # int16 covers [-32768, 32767]: the lowest `levels` values are kept. Comparing in
    # float32, in place, is exact for these integers and several times faster than making
    # a bool tensor and converting it.
    mask = words.view(torch.int16)[:count].to(torch.float32)
    return mask.lt_(levels - _MASK_LEVELS // 2).mul_(_MASK_LEVELS / levels).view(shape)


class DropoutEncoder(nn.Module):
    """e(s) = Linear(obs,H)-ReLU-Dropout(p)-Linear(H,H)-ReLU-Dropout(p)."""

    def __init__(self, obs_size: int, hidden_size: int, dropout_p: float):
        super().__init__()
        if not 0.0 <= dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {dropout_p}")
        self.fc1 = nn.Linear(obs_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, hidden_size)
        self.dropout_p = dropout_p

    @property
    def hidden_size(self) -> int:
        return self.fc1.out_features

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # Dropout is always on: it is part of the model here, not a training trick.
        mask1, mask2 = self.draw_masks((*obs.shape[:-1], self.hidden_size))
        return self.forward_masked(obs, mask1, mask2)

    def draw_masks(self, shape: tuple[int, ...],
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Fresh keep-masks of both dropout layers, each of ``shape`` (one random draw)."""
        if self.dropout_p == 0.0:
            ones = torch.ones(shape)
            return ones, ones
        mask1, mask2 = keep_mask((2, *shape), 1.0 - self.dropout_p, generator).unbind(0)
        return mask1, mask2

    def forward_masked(self, obs: torch.Tensor, mask1: torch.Tensor,
                       mask2: torch.Tensor) -> torch.Tensor:
        """The encoder with given scaled keep-masks (see ``keep_mask``).

        Masks broadcast against the hidden layers, so the first linear layer runs once
        however many masks there are: obs (B, obs) with masks (N, B, H) gives (N, B, H).
        """
        # In-place ReLU on a fresh layer output: autograd keeps only what relu's backward needs.
        h = F.relu(self.fc1(obs), inplace=True) * mask1
        return F.relu(self.fc2(h), inplace=True) * mask2


class GaussianPolicy(nn.Module):
    """Tanh-squashed Gaussian policy on top of the dropout encoder, scaled to the action bounds."""

    def __init__(self, obs_size: int, action_size: int, hidden_size: int = HIDDEN_SIZE,
                 dropout_p: float = DROPOUT_P, action_low: float | torch.Tensor = -1.0,
                 action_high: float | torch.Tensor = 1.0):
        super().__init__()
        self.obs_size = obs_size
        self.action_size = action_size
        self.hidden_size = hidden_size
        self.encoder = DropoutEncoder(obs_size, hidden_size, dropout_p)
        # The mean and log-std heads, stacked into one layer: rows [:act] give the mean.
        self.heads = nn.Linear(hidden_size, 2 * action_size)
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(action_size).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(action_size).clone()
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    @property
    def dropout_p(self) -> float:
        return self.encoder.dropout_p

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the pre-tanh Gaussian (one dropout draw)."""
        mean, log_std = float32_linear(self.heads, self.encoder(obs)).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, pre_tanh: torch.Tensor) -> torch.Tensor:
        return torch.tanh(pre_tanh) * self.action_scale + self.action_bias

    def log_prob(self, pre_tanh: torch.Tensor, mean: torch.Tensor,
                 log_std: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) of the squashed action a = squash(pre_tanh), summed over action dims."""
        gaussian = -0.5 * ((pre_tanh - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
        log_det_tanh = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
        return (gaussian - log_det_tanh - torch.log(self.action_scale)).sum(-1)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                 torch.Tensor, torch.Tensor]:
        """Reparameterised sample: (action, log_prob, pre_tanh, mean, log_std)."""
        mean, log_std = self.distribution(obs)
        pre_tanh = mean + log_std.exp() * torch.randn_like(mean)
        return self.squash(pre_tanh), self.log_prob(pre_tanh, mean, log_std), pre_tanh, mean, log_std

    @torch.inference_mode()  # acting never meets autograd; cheaper per op than no_grad
    def act(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """Action for acting: the squashed mean (task mode) or a sample (exploration)."""
        mean, log_std = self.distribution(obs)
        if deterministic:
            return self.squash(mean)
        return self.squash(mean + log_std.exp() * torch.randn_like(mean))


class TwinCritic(nn.Module):
    """Two Q networks, each Linear(obs+act,H)-ReLU-Linear(H,H)-ReLU-Linear(H,1).

    (Stacking the twins' weights into batched matmuls was measured slower on the CPU than
    two plain MLPs: torch's bmm backward copies its operands.)
    """

    def __init__(self, obs_size: int, action_size: int, hidden_size: int = HIDDEN_SIZE, n_critics: int = 2):
        super().__init__()
        self.obs_size = obs_size
        self.action_size = action_size
        self.hidden_size = hidden_size
        self.q_networks = nn.ModuleList(
            nn.Sequential(nn.Linear(obs_size + action_size, hidden_size), nn.ReLU(inplace=True),
                          nn.Linear(hidden_size, hidden_size), nn.ReLU(inplace=True),
                          nn.Linear(hidden_size, 1))
            for _ in range(n_critics))

    def forward(self, obs: torch.Tensor, action: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """Q values of shape (n_critics, B) for a batch (B, obs), (B, act).

        ``frozen``: use the weights as constants, so gradients reach the inputs only
        (the policy loss differentiates Q through the action, never into the critic).
        """
        x = torch.cat([obs, action], dim=-1)
        return torch.stack([_q_value(q, x, frozen) for q in self.q_networks])


def _q_value(mlp: nn.Sequential, x: torch.Tensor, frozen: bool) -> torch.Tensor:
    *hidden, output = mlp
    for layer in hidden:
        x = F.linear(x, *_weights(layer, frozen)) if isinstance(layer, nn.Linear) else layer(x)
    return float32_linear(output, x, frozen).squeeze(-1)


def _weights(layer: nn.Linear, frozen: bool) -> tuple[torch.Tensor, torch.Tensor]:
    if frozen:
        return layer.weight.detach(), layer.bias.detach()
    return layer.weight, layer.bias


def float32_linear(layer: nn.Linear, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
    """An output layer, in float32 also under bfloat16 autocast (``LearnerConfig.bf16_matmuls``):
    bf16's 8-bit mantissa would round a Q value of 800 to steps of 4, more than a TD error."""
    with torch.autocast("cpu", enabled=False):
        return F.linear(x.float(), *_weights(layer, frozen))
