"""`sero bench learner`: its keys and arithmetic, and that its d^u baseline measures the same d^u.

Only the shape of the result is tested here; the speed targets are what the bench reports.
"""
from __future__ import annotations

import statistics

import pytest
import torch

from sero_ros.tools.bench_learner import _reference_distance, bench_learner
from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.uncertainty import UncertaintyEstimator

pytest.importorskip("stable_baselines3")


def test_bench_learner_reports_both_sides_and_their_ratios() -> None:
    result = bench_learner("hopper", rounds=2, updates_per_round=2, states=20)
    for key in ("updates_per_s", "bf16_updates_per_s", "baseline_updates_per_s", "uncertainty_us_per_state",
                "reference_uncertainty_us_per_state"):
        assert result[key] > 0, key
    # Up to the rounding of the reported rates (to 0.01: a few updates/s on a loaded machine).
    assert result["ratio"] == pytest.approx(result["updates_per_s"] / result["baseline_updates_per_s"], rel=0.02)
    assert result["bf16_ratio"] == pytest.approx(result["bf16_updates_per_s"] / result["baseline_updates_per_s"],
                                                 rel=0.02)
    assert result["uncertainty_speedup"] == pytest.approx(
        result["reference_uncertainty_us_per_state"] / result["uncertainty_us_per_state"], rel=0.02)
    assert result["mc_samples"] == 30


def test_reference_distance_is_the_same_quantity_as_the_estimator() -> None:
    torch.manual_seed(3)
    policy = GaussianPolicy(11, 3)
    obs = torch.randn(11)
    # sigma_max near the typical variance, so d^u stays inside (0, 1) and is not clamped.
    typical = torch.stack([torch.stack([policy.encoder(obs) for _ in range(30)]).var(0) for _ in range(20)]).mean(0)
    sigma_max = typical * 4 + 1e-6
    estimator = UncertaintyEstimator(policy, sigma_max, n_samples=30)
    ours = [float(estimator(obs)) for _ in range(300)]
    reference = [_reference_distance(policy, obs, sigma_max) for _ in range(300)]
    assert 0.05 < statistics.mean(ours) < 0.95
    # Two Monte Carlo estimates of one expectation: equal within a few standard errors.
    spread = (statistics.pvariance(ours) / 300 + statistics.pvariance(reference) / 300) ** 0.5
    assert abs(statistics.mean(ours) - statistics.mean(reference)) < 5 * spread + 1e-3


def test_reference_distance_without_dropout_is_zero() -> None:
    policy = GaussianPolicy(5, 2, dropout_p=0.0)
    assert _reference_distance(policy, torch.randn(5), torch.ones(256)) == 0.0


def test_more_rounds_than_timed_states_are_refused() -> None:
    """Each round times a chunk of the states: with more rounds than states a chunk is empty."""
    from sero_ros.cli import main

    with pytest.raises(SystemExit):
        main(["bench", "learner", "--rounds", "2001"])
    with pytest.raises(ValueError, match="--rounds 2001: at most 2000"):
        bench_learner(rounds=2001)
