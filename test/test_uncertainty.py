"""MC-dropout variance, the uncertainty distance d^u and sigma_max (docs/METHOD.md, "Uncertainty distance").

d^u = sum_i w_i u_i, u_i = sigma_u_i / sigma_max_i, w_i = u_i / sum_j u_j, clamped to [0, 1].
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sero_ros.core.agent import Agent, AgentSpec
from sero_ros.core.methods import method_config
from sero_ros.core.networks import DropoutEncoder, GaussianPolicy, keep_mask
from sero_ros.core.replay import ReplayBuffer
from sero_ros.core.uncertainty import (NONFINITE_DISTANCE, SigmaMax, UncertaintyEstimator, mc_dropout_variance,
                                       sigma_max_over, uncertainty_distance)


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def _by_hand(variance: list[float], sigma_max: list[float]) -> tuple[list[float], list[float], float]:
    """u, w and d^u of one vector, written out in plain Python (sigma_max > 0 everywhere)."""
    u = [v / s for v, s in zip(variance, sigma_max)]
    total = sum(u)
    w = [x / total for x in u] if total > 0 else [0.0] * len(u)
    return u, w, min(1.0, max(0.0, sum(wi * ui for wi, ui in zip(w, u))))


# -- d^u on hand-computable vectors ---------------------------------------------------------

def test_weighted_mean_above_one_is_clamped() -> None:
    u, w, d = _by_hand([1, 2, 0, 1], [1, 1, 1, 2])
    assert u == [1, 2, 0, 0.5]
    assert w == pytest.approx([1 / 3.5, 2 / 3.5, 0, 0.5 / 3.5])
    assert sum(w) == pytest.approx(1.0)
    # Unclamped: (1 + 4 + 0 + 0.25) / 3.5 = 1.5 -> clamped to 1.
    assert sum(wi * ui for wi, ui in zip(w, u)) == pytest.approx(1.5)
    assert uncertainty_distance(_t([1, 2, 0, 1]), _t([1, 1, 1, 2])).item() == pytest.approx(1.0)
    assert d == 1.0


def test_weighted_mean_below_one() -> None:
    # u = [0.2, 0.4, 0.1, 0]: sum 0.7, sum of squares 0.21 -> d^u = 0.3 (the plain mean is 0.175).
    d = uncertainty_distance(_t([0.2, 0.8, 0.3, 0.0]), _t([1, 2, 3, 5])).item()
    assert d == pytest.approx(0.3, abs=1e-6)
    assert d == pytest.approx(_by_hand([0.2, 0.8, 0.3, 0.0], [1, 2, 3, 5])[2], abs=1e-6)


def test_weights_emphasise_the_uncertain_elements() -> None:
    # One very uncertain element among quiet ones is not averaged away: u = [0.9, 0.01 x 9].
    variance = _t([0.9] + [0.01] * 9)
    d = uncertainty_distance(variance, torch.ones(10)).item()
    expected = (0.81 + 9 * 0.0001) / (0.9 + 0.09)
    assert d == pytest.approx(expected, rel=1e-5)
    assert d > 0.8 > variance.mean().item()


def test_constant_ratio_gives_that_ratio_and_is_scale_free() -> None:
    sigma_max = _t([0.5, 1.0, 2.0, 4.0])
    assert uncertainty_distance(0.7 * sigma_max, sigma_max).item() == pytest.approx(0.7, abs=1e-6)
    variance = _t([0.1, 0.3, 0.05, 0.2])
    base = uncertainty_distance(variance, sigma_max)
    assert uncertainty_distance(1e3 * variance, 1e3 * sigma_max).item() == pytest.approx(base.item(), rel=1e-5)


def test_all_zero_variance_is_distance_zero() -> None:
    assert uncertainty_distance(torch.zeros(4), _t([1, 1, 1, 2])).item() == 0.0
    assert uncertainty_distance(torch.zeros(4), torch.zeros(4)).item() == 0.0


def test_random_vectors_match_the_formula() -> None:
    g = torch.Generator().manual_seed(3)
    for _ in range(20):
        variance = torch.rand(16, generator=g) * 0.5
        sigma_max = torch.rand(16, generator=g) + 0.5
        d = uncertainty_distance(variance, sigma_max).item()
        assert d == pytest.approx(_by_hand(variance.tolist(), sigma_max.tolist())[2], abs=1e-6)
        u = variance / sigma_max
        # A weighted mean with weights proportional to u is at least the plain mean (Cauchy-Schwarz).
        assert d >= min(1.0, u.mean().item()) - 1e-6


def test_batch_equals_each_vector() -> None:
    g = torch.Generator().manual_seed(0)
    sigma_max = torch.rand(8, generator=g) + 0.1
    variance = torch.rand(5, 8, generator=g) * torch.tensor([0.1, 0.5, 1.0, 2.0, 0.0])[:, None]
    batch = uncertainty_distance(variance, sigma_max)
    assert batch.shape == (5,)
    for row, d in zip(variance, batch):
        assert d.item() == pytest.approx(uncertainty_distance(row, sigma_max).item(), abs=1e-7)
    assert batch[4].item() == 0.0
    assert ((batch >= 0) & (batch <= 1)).all()


def test_zero_sigma_max_elements() -> None:
    """Documented: sigma_max is floored (SIGMA_MAX_FLOOR), so a unit that never varied in training
    and varies now has an enormous u and drives d^u to 1; one that still does not vary adds nothing."""
    d = uncertainty_distance(_t([0, 3, 1]), _t([0, 0, 2]))
    assert torch.isfinite(d) and d.item() == 1.0
    # A realistic float32 variance on a sigma_max-0 unit among quiet ones is enough.
    assert uncertainty_distance(_t([1e-6, 0.01, 0.01]), _t([0, 1, 1])).item() == 1.0
    # Never-varying units with sigma_max 0: nothing is uncertain there; the rest decides.
    assert uncertainty_distance(_t([0, 0, 0.2]), _t([0, 0, 1])).item() == pytest.approx(0.2, rel=1e-6)
    assert uncertainty_distance(torch.zeros(3), torch.zeros(3)).item() == 0.0
    batch = uncertainty_distance(_t([[0, 0, 0.2], [0, 3, 1], [0, 0, 0]]), _t([0, 0, 1]))
    assert batch.tolist() == pytest.approx([0.2, 1.0, 0.0], rel=1e-6)


def test_nan_variance_stays_nan() -> None:
    """Documented: a NaN input is not hidden by the clamp, so callers see it."""
    assert torch.isnan(uncertainty_distance(_t([0.1, float("nan"), 0.2]), torch.ones(3)))


def test_size_mismatch_is_rejected() -> None:
    with pytest.raises(ValueError, match="4 elements.*3"):
        uncertainty_distance(torch.zeros(4), torch.ones(3))


# -- sigma_max ------------------------------------------------------------------------------

def test_sigma_max_is_the_elementwise_max_over_vectors_and_batches() -> None:
    running = SigmaMax(3)
    assert torch.equal(running.value, torch.zeros(3))
    running.update(_t([0.1, 0.5, 0.0]))
    assert torch.equal(running.value, _t([0.1, 0.5, 0.0]))
    running.update(_t([[0.3, 0.2, 0.0], [0.0, 0.1, 0.7]]))
    assert torch.equal(running.value, _t([0.3, 0.5, 0.7]))
    running.update(_t([0.2, 0.2, 0.2]))  # lower everywhere: no change
    assert torch.equal(running.value, _t([0.3, 0.5, 0.7]))
    running.update(_t([[[0.0, 0.9, 0.0]], [[0.4, 0.0, 0.0]]]))  # any leading shape
    assert torch.equal(running.value, _t([0.4, 0.9, 0.7]))


def _policy(seed: int = 0, obs_size: int = 5, hidden: int = 32, p: float = 0.1) -> GaussianPolicy:
    torch.manual_seed(seed)
    return GaussianPolicy(obs_size, 2, hidden, p)


def test_sigma_max_over_equals_a_manual_max() -> None:
    policy = _policy()
    states = torch.randn(23, 5)
    torch.manual_seed(42)
    value = sigma_max_over(policy, states, n_samples=10, chunk_size=7)
    # The same chunks with the same random stream, maximum taken by hand.
    torch.manual_seed(42)
    per_state = torch.cat([mc_dropout_variance(policy, states[i:i + 7], 10) for i in range(0, 23, 7)])
    assert per_state.shape == (23, 32)
    manual = torch.tensor([max(column) for column in per_state.T.tolist()])
    assert torch.allclose(value, manual, rtol=0, atol=0)
    assert (value >= per_state).all()
    with pytest.raises(ValueError):
        sigma_max_over(policy, states[:0])


def test_training_states_are_within_sigma_max() -> None:
    """With the same random stream, every visited state's variance is at most sigma_max, each
    element's maximum is some visited state's, and so d^u <= 1 without the clamp's help."""
    policy = _policy(1)
    states = torch.randn(40, 5)
    torch.manual_seed(7)
    sigma_max = sigma_max_over(policy, states, 30)
    torch.manual_seed(7)
    variance = mc_dropout_variance(policy, states, 30)
    assert (variance <= sigma_max).all()
    assert (variance == sigma_max).any(dim=0).all()
    u = variance / sigma_max
    unclamped = (u * u).sum(-1) / u.sum(-1)
    assert (unclamped <= 1.0).all()
    assert torch.allclose(uncertainty_distance(variance, sigma_max), unclamped)


# -- MC-dropout variance ----------------------------------------------------------------------

@pytest.mark.parametrize("batch", [None, 1, 6])
def test_batched_variance_equals_a_loop_with_the_same_masks(batch: int | None) -> None:
    policy = _policy(2)
    n = 12
    obs = torch.randn(5) if batch is None else torch.randn(batch, 5)
    rows = obs.reshape(1, -1) if batch is None else obs
    generator = torch.Generator().manual_seed(123)
    mask1, mask2 = policy.encoder.draw_masks((n, rows.shape[0], policy.hidden_size), generator)
    samples = []
    for k in range(n):  # one dropout pass per sample, through the plain layers
        h = torch.relu(rows @ policy.encoder.fc1.weight.T + policy.encoder.fc1.bias) * mask1[k]
        samples.append(torch.relu(h @ policy.encoder.fc2.weight.T + policy.encoder.fc2.bias) * mask2[k])
    stacked = torch.stack(samples)
    expected = stacked.var(dim=0, unbiased=True)
    mean = sum(samples) / n
    by_hand = sum((s - mean) ** 2 for s in samples) / (n - 1)
    assert torch.allclose(expected, by_hand, atol=1e-6)
    if batch is None:
        expected = expected[0]

    variance = mc_dropout_variance(policy, obs, n, generator=torch.Generator().manual_seed(123))
    assert variance.shape == ((policy.hidden_size,) if batch is None else (batch, policy.hidden_size))
    assert torch.allclose(variance, expected, rtol=1e-5, atol=1e-7)
    assert variance.sum() > 0


def test_single_state_equals_batch_of_one_and_rows_are_independent() -> None:
    policy = _policy(3)
    obs = torch.randn(4, 5)
    single = mc_dropout_variance(policy, obs[2], 10, generator=torch.Generator().manual_seed(5))
    one = mc_dropout_variance(policy, obs[2:3], 10, generator=torch.Generator().manual_seed(5))
    assert single.shape == (32,) and one.shape == (1, 32)
    assert torch.equal(single, one[0])
    # A batch is not one state repeated: different states have different variances.
    batch = mc_dropout_variance(policy, obs, 10, generator=torch.Generator().manual_seed(5))
    assert batch.shape == (4, 32)
    assert not torch.allclose(batch[0], batch[1])


def test_no_dropout_means_no_variance() -> None:
    policy = _policy(4, p=0.0)
    variance = mc_dropout_variance(policy, torch.randn(3, 5), 5)
    # Identical passes: zero up to the rounding of their float32 mean.
    assert variance.shape == (3, 32) and variance.abs().max() < 1e-12


@pytest.mark.parametrize("n", [0, 1])
def test_fewer_than_two_samples_are_rejected(n: int) -> None:
    with pytest.raises(ValueError, match="n_samples"):
        mc_dropout_variance(_policy(), torch.randn(5), n)


def test_variance_converges_to_the_dropout_variance_of_the_last_layer() -> None:
    """For the second dropout alone, Var[h m / q] = h^2 (1 - q) / q element-wise (q keep probability)."""
    encoder = DropoutEncoder(3, 16, 0.25)
    obs = torch.randn(3)
    h1 = torch.relu(encoder.fc1(obs))
    h2 = torch.relu(encoder.fc2(h1))
    n = 40_000
    g = torch.Generator().manual_seed(9)
    _, mask2 = encoder.draw_masks((n, 16), g)
    samples = h2 * mask2                      # first layer without dropout: only the second varies
    empirical = samples.var(dim=0)
    q = 0.75
    exact = h2 ** 2 * (1 - q) / q
    # Relative std of the sample variance of this two-point law: sqrt((kurtosis - 1) / n) ~ 0.6 %.
    assert torch.allclose(empirical, exact, rtol=0.06, atol=1e-6)


# -- keep masks -------------------------------------------------------------------------------

@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_keep_mask_fraction_and_mean(p: float) -> None:
    q = 1.0 - p
    count = 200_000
    mask = keep_mask((count,), q, torch.Generator().manual_seed(int(p * 100)))
    kept = (mask > 0).float()
    # Binomial(count, q): std of the kept fraction sqrt(q(1-q)/count); allow 5 std.
    tolerance = 5 * math.sqrt(q * (1 - q) / count) + 1 / 65536
    assert abs(kept.mean().item() - q) < tolerance
    # Kept entries are all the same scale ~ 1/q; the mean is ~ 1 with the same relative tolerance.
    values = mask[mask > 0].unique()
    assert len(values) == 1 and values.item() == pytest.approx(1 / q, rel=1e-4)
    assert abs(mask.mean().item() - 1.0) < tolerance / q
    assert set(mask.unique().tolist()) <= {0.0, values.item()}


def test_keep_mask_shape_reproducibility_and_independence() -> None:
    a = keep_mask((3, 5, 7), 0.9, torch.Generator().manual_seed(1))
    b = keep_mask((3, 5, 7), 0.9, torch.Generator().manual_seed(1))
    assert a.shape == (3, 5, 7) and a.dtype == torch.float32
    assert torch.equal(a, b)
    big = keep_mask((2, 100_000), 0.5, torch.Generator().manual_seed(2))
    # The two layers' masks come from different bits: their agreement is ~ 1/2, not 1.
    agreement = (big[0] > 0).eq(big[1] > 0).float().mean().item()
    assert abs(agreement - 0.5) < 5 * math.sqrt(0.25 / 100_000)
    # Neighbouring entries (cut from the same 64-bit word) are uncorrelated too.
    flat = (big[0] > 0).float()
    correlation = torch.corrcoef(torch.stack([flat[:-1], flat[1:]]))[0, 1].item()
    assert abs(correlation) < 5 / math.sqrt(100_000)


def test_draw_masks_shape_and_zero_dropout() -> None:
    encoder = DropoutEncoder(4, 8, 0.1)
    m1, m2 = encoder.draw_masks((3, 2, 8), torch.Generator().manual_seed(0))
    assert m1.shape == m2.shape == (3, 2, 8)
    assert not torch.equal(m1, m2)
    ones1, ones2 = DropoutEncoder(4, 8, 0.0).draw_masks((2, 8))
    assert torch.equal(ones1, torch.ones(2, 8)) and torch.equal(ones2, torch.ones(2, 8))
    with pytest.raises(ValueError):
        DropoutEncoder(4, 8, 1.0)


def test_dropout_stays_on_in_the_forward_pass() -> None:
    policy = _policy(5)
    obs = torch.randn(5)
    torch.manual_seed(0)
    outputs = torch.stack([policy.encoder(obs) for _ in range(50)])
    assert outputs.var(dim=0).sum() > 0
    policy.eval()  # eval mode does not switch it off either: it is part of the model
    assert torch.stack([policy.encoder(obs) for _ in range(50)]).var(dim=0).sum() > 0


# -- the estimator ----------------------------------------------------------------------------

def test_estimator_is_the_distance_of_the_variance() -> None:
    policy = _policy(6)
    sigma_max = torch.rand(32) + 0.01
    estimator = UncertaintyEstimator(policy, sigma_max, n_samples=8)
    obs = torch.randn(3, 5)
    torch.manual_seed(11)
    d = estimator(obs)
    torch.manual_seed(11)
    expected = uncertainty_distance(mc_dropout_variance(policy, obs, 8), sigma_max)
    assert d.shape == (3,) and torch.equal(d, expected)
    assert estimator(obs[0]).shape == ()
    with pytest.raises(ValueError, match="sigma_max must have shape"):
        UncertaintyEstimator(policy, torch.ones(1, 32))


def test_the_distance_acted_on_is_clamped_and_a_non_finite_one_is_the_worst_counted() -> None:
    estimator = UncertaintyEstimator(_policy(6), torch.rand(32) + 0.01, n_samples=8)
    acted = [estimator.acting_distance(d) for d in (0.0, 0.25, 1.0, 2.5, 1e30)]
    assert acted == [0.0, 0.25, 1.0, 1.0, 1.0] and estimator.nonfinite_distances == 0
    assert [estimator.acting_distance(d) for d in (math.nan, math.inf)] == [1.0, 1.0]
    assert estimator.nonfinite_distances == 2


def test_a_non_finite_state_distance_is_reported_to_the_caller() -> None:
    estimator = UncertaintyEstimator(_policy(6), torch.full((32,), math.nan), n_samples=8)   # d^u NaN
    told: list[str] = []
    assert estimator.state_distance(np.ones(5, dtype=np.float32), on_nonfinite=told.append) == 1.0
    assert told == [NONFINITE_DISTANCE] and estimator.nonfinite_distances == 1
    fine = UncertaintyEstimator(_policy(6), torch.rand(32) + 0.01, n_samples=8)
    fine.state_distance(np.ones(5, dtype=np.float32), on_nonfinite=told.append)
    assert told == [NONFINITE_DISTANCE] and fine.nonfinite_distances == 0


def test_retraining_d_u_is_pi_orgs_not_the_moving_policys() -> None:
    """After retraining updates the policy has moved; d^u still comes from the frozen pi_org."""
    torch.manual_seed(5)
    agent = Agent(AgentSpec("half_cheetah", 5, 2, hidden_size=32, mc_samples=10),
                  method_config("sac", 0.0, 0.0, batch_size=16), sigma_max=torch.rand(32) + 0.01)
    agent.begin_retraining(method_config("sero", 3.0, 0.5, batch_size=16))
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(5, 2, 64)
    for _ in range(64):
        replay.add(rng.normal(size=5), rng.uniform(-1, 1, 2), rng.normal(size=5), 1.0, False, False, 0.5, 0.5)
    for _ in range(20):
        agent.learner.update(replay.sample(16, rng))
    obs = torch.randn(5)

    def distance(policy: GaussianPolicy) -> float:
        torch.manual_seed(9)
        return float(uncertainty_distance(mc_dropout_variance(policy, obs, 10), agent.sigma_max))

    estimator = agent.uncertainty_estimator()
    torch.manual_seed(9)
    assert float(estimator(obs)) == distance(agent.policy_org)
    assert distance(agent.policy) != distance(agent.policy_org)


def test_retraining_a_retrained_agent_keeps_its_pi_org(tmp_path) -> None:
    """sigma_max belongs to pi_org's encoder: a second retraining start (``sero retrain`` from a
    retrained checkpoint) keeps the pi_org saved with it, not the moved policy."""
    torch.manual_seed(5)
    spec = AgentSpec("half_cheetah", 5, 2, hidden_size=32, mc_samples=10)
    agent = Agent(spec, method_config("sac", 0.0, 0.0, batch_size=16), sigma_max=torch.rand(32) + 0.01)
    agent.begin_retraining(method_config("sero", 3.0, 0.5, batch_size=16))
    original = {name: tensor.clone() for name, tensor in agent.policy_org.state_dict().items()}
    with torch.no_grad():
        for parameter in agent.policy.parameters():   # retraining moved the policy
            parameter.add_(0.5)
    agent.save(tmp_path / "retrained.safetensors", method="sero")
    loaded, _ = Agent.load(tmp_path / "retrained.safetensors", "half_cheetah", 5, 2)
    loaded.begin_retraining(method_config("sero", 3.0, 0.5, batch_size=16))
    for name, tensor in loaded.policy_org.state_dict().items():
        assert torch.equal(tensor, original[name]), name
    assert not torch.equal(loaded.policy.state_dict()["encoder.fc1.weight"], original["encoder.fc1.weight"])


def test_unclamped_distance_tells_how_far_beyond_the_trained_range() -> None:
    # u = (2, 0): d^u = (4 + 0) / (2 + 0) = 2 before the clamp, 1 after it.
    variance, sigma_max = torch.tensor([2.0, 0.0]), torch.tensor([1.0, 1.0])
    assert uncertainty_distance(variance, sigma_max, clamp=False).item() == pytest.approx(2.0)
    assert uncertainty_distance(variance, sigma_max).item() == 1.0
