"""The study's methods as settings of the one learner, and its hyperparameters.

Without torch: the nodes' parameter descriptions and the command line name the methods
and their choices without loading the networks (docs/METHOD.md, "Methods compared"
and "Hyperparameters").
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal, get_args

RewardMode = Literal["task", "zero", "sero"]
Criterion = Literal["explicit", "own"]
Divergence = Literal["sampled", "kl"]
REWARD_MODES: tuple[str, ...] = get_args(RewardMode)
CRITERIA: tuple[str, ...] = get_args(Criterion)
DIVERGENCES: tuple[str, ...] = get_args(Divergence)

# The study's network and uncertainty sizes (docs/METHOD.md, "Networks", "Hyperparameters").
HIDDEN_SIZE = 256
DROPOUT_P = 0.1
MC_SAMPLES = 30
"""N: MC-dropout passes per state for d^u."""
MC_SAMPLES_MAX = 1000
"""The most N the nodes and `sero train` take: d^u's passes (and sigma_max's) grow with it."""
BATCH_SIZE = 256
RECOVERED_FRACTION = 0.9
"""Recovered: a return at this share of the trained policy's Normal-task return or more (offline,
an evaluation of a retraining run; online, ``sero demo --until-recovered``, a whole task-mode
episode)."""


@dataclass(frozen=True)
class LearnerConfig:
    """Hyperparameters (the study's by default) and the method switches."""

    gamma: float = 0.99
    tau: float = 0.005
    policy_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-5
    batch_size: int = BATCH_SIZE
    initial_alpha: float = 1.0
    target_entropy: float | None = None
    """None: -|A|."""
    reward: RewardMode = "task"
    """task: r^e everywhere; zero: r^e in-distribution, 0 otherwise; sero: r^e or -lambda d^u(s')."""
    criterion: Criterion = "explicit"
    """explicit: the task's predicate; own: d^u(s) < uncertainty_threshold."""
    aux_coef: float = 0.0
    """lambda of the auxiliary reward."""
    upc_coef: float = 0.0
    """c of uncertainty-aware policy consolidation; 0 turns UPC off."""
    divergence: Divergence = "sampled"
    """sampled: -log pi(a_org|s), a_org ~ pi_org (the study's code); kl: KL(pi || pi_org)."""
    uncertainty_threshold: float = 0.4
    """epsilon of the own criterion."""
    bf16_matmuls: bool = False
    """Hidden layers' matrix products in bfloat16 (CPU autocast); output layers, losses and
    the optimiser stay float32. Faster where the CPU has bf16 instructions; experimental:
    docs/RESULTS.md has the one retraining check so far."""

    def __post_init__(self) -> None:
        checks = {
            "reward": (self.reward, REWARD_MODES),
            "criterion": (self.criterion, CRITERIA),
            "divergence": (self.divergence, DIVERGENCES),
        }
        for name, (value, allowed) in checks.items():
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        for name in ("aux_coef", "upc_coef", "tau", "gamma"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.uncertainty_threshold <= 1.0:
            raise ValueError(f"uncertainty_threshold must be in [0, 1], got {self.uncertainty_threshold}")

    def as_dict(self) -> dict:
        return asdict(self)


# The study's methods as settings. aux_coef / upc_coef of 1.0 are placeholders for the
# task's lambda and c, filled in by method_config.
METHODS: dict[str, dict] = {
    "sac": dict(reward="task"),
    "sac-env": dict(reward="task"),
    "sac-zero": dict(reward="zero", criterion="explicit"),
    "sero": dict(reward="sero", criterion="explicit", aux_coef=1.0, upc_coef=1.0),
    "sero-oc": dict(reward="sero", criterion="own", aux_coef=1.0, upc_coef=1.0),
    "sero-aux": dict(reward="sero", criterion="explicit", aux_coef=1.0, upc_coef=0.0),
    "sero-upc": dict(reward="sero", criterion="explicit", aux_coef=0.0, upc_coef=1.0),
}
RETRAIN_METHODS = tuple(name for name in METHODS if name != "sac")


def method_config(method: str, aux_coef: float, upc_coef: float, **overrides) -> LearnerConfig:
    """The LearnerConfig of one of the study's methods with the task's lambda and c."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    settings = dict(METHODS[method])
    settings["aux_coef"] = settings.get("aux_coef", 0.0) * aux_coef
    settings["upc_coef"] = settings.get("upc_coef", 0.0) * upc_coef
    settings.update(overrides)
    return LearnerConfig(**settings)
