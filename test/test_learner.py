"""The SAC / SeRO learner: rewards of every method, divergences, UPC weight, critic target, networks.

Expected values follow docs/METHOD.md:
    r_t = r^e_t if s_t is in-distribution, else -lambda d^u(s_{t+1});  SAC-zero: 0; SAC-env: r^e
    "in-distribution": the task's predicate (explicit) or d^u(s_t) < epsilon (own criterion, SeRO+OC)
    policy loss += c (1 - d^u(s)) D(pi(.|s), pi_org(.|s))
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution, kl_divergence

from sero_ros.core.learner import Learner, gaussian_kl, in_distribution_mask, training_reward, upc_divergence
from sero_ros.core.methods import METHODS, RETRAIN_METHODS, LearnerConfig, method_config
from sero_ros.core.networks import LOG_STD_MAX, LOG_STD_MIN, GaussianPolicy, TwinCritic
from sero_ros.core.replay import Batch, ReplayBuffer


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


# -- the reward of each method ----------------------------------------------------------------

LAMBDA, C = 3.0, 0.5   # HalfCheetah's lambda and c

# Six transitions with known flags. d^u(s) straddles epsilon = 0.4 (one exactly at it).
REWARD_BATCH = dict(
    task_reward=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
    in_distribution=[1.0, 0.0, 1.0, 0.0, 1.0, 0.0],    # the task's predicate on s_t
    uncertainty=[0.1, 0.2, 0.5, 0.6, 0.4, 0.39],        # d^u(s_t)
    next_uncertainty=[0.3, 0.7, 0.9, 0.2, 0.5, 1.0],    # d^u(s_{t+1})
)

EXPECTED_REWARD = {
    # plain SAC of the training phase and SAC-env: r^e everywhere
    "sac": [1, 2, 3, 4, 5, 6],
    "sac-env": [1, 2, 3, 4, 5, 6],
    # SAC-zero: r^e in-distribution (explicit), 0 otherwise
    "sac-zero": [1, 0, 3, 0, 5, 0],
    # SeRO: r^e in-distribution (explicit), -lambda d^u(s') otherwise
    "sero": [1, -3 * 0.7, 3, -3 * 0.2, 5, -3 * 1.0],
    # SeRO-aux (no UPC) has SeRO's reward
    "sero-aux": [1, -3 * 0.7, 3, -3 * 0.2, 5, -3 * 1.0],
    # SeRO-UPC: lambda = 0, so OOD states score 0
    "sero-upc": [1, 0, 3, 0, 5, 0],
    # SeRO+OC: in-distribution is d^u(s) < 0.4: [T, T, F, F, F (0.4 is not < 0.4), T]
    "sero-oc": [1, 2, -3 * 0.9, -3 * 0.2, -3 * 0.5, 6],
}


def _batch(size: int | None = None, obs_size: int = 3, action_size: int = 2, seed: int = 0, **columns) -> Batch:
    size = size or len(next(iter(columns.values())))
    g = torch.Generator().manual_seed(seed)
    defaults = dict(task_reward=torch.zeros(size), terminated=torch.zeros(size), in_distribution=torch.ones(size),
                    uncertainty=torch.zeros(size), next_uncertainty=torch.zeros(size))
    defaults.update({k: _t(v) for k, v in columns.items()})
    return Batch(obs=torch.randn(size, obs_size, generator=g),
                 action=torch.rand(size, action_size, generator=g) * 2 - 1,
                 next_obs=torch.randn(size, obs_size, generator=g), **defaults)


def test_the_methods_are_the_studys() -> None:
    assert set(RETRAIN_METHODS) == {"sac-env", "sac-zero", "sero", "sero-oc", "sero-aux", "sero-upc"}
    assert set(METHODS) == set(RETRAIN_METHODS) | {"sac"}


@pytest.mark.parametrize("method", sorted(EXPECTED_REWARD))
def test_reward_of_each_method(method: str) -> None:
    config = method_config(method, LAMBDA, C)
    reward = training_reward(_batch(**REWARD_BATCH), config)
    assert reward.dtype == torch.float32 and reward.shape == (6,)
    assert torch.allclose(reward, _t(EXPECTED_REWARD[method]), rtol=0, atol=1e-6), reward


def test_reward_uses_next_state_uncertainty_and_lambda_scales_it() -> None:
    batch = _batch(**REWARD_BATCH)
    for lam in (0.5, 1.0, 3.0):
        reward = training_reward(batch, method_config("sero", lam, C))
        ood = batch.in_distribution < 0.5
        assert torch.allclose(reward[ood], -lam * batch.next_uncertainty[ood])
        assert torch.equal(reward[~ood], batch.task_reward[~ood])
        assert not torch.allclose(reward[ood], -lam * batch.uncertainty[ood])


def test_in_distribution_masks() -> None:
    batch = _batch(**REWARD_BATCH)
    explicit = in_distribution_mask(batch, method_config("sero", LAMBDA, C))
    assert explicit.tolist() == [True, False, True, False, True, False]
    own = in_distribution_mask(batch, method_config("sero-oc", LAMBDA, C))
    assert own.tolist() == [True, True, False, False, False, True]
    tighter = in_distribution_mask(batch, method_config("sero-oc", LAMBDA, C, uncertainty_threshold=0.15))
    assert tighter.tolist() == [True, False, False, False, False, False]


EXPECTED_CONFIG = {   # method: (reward, criterion, lambda, c)
    "sac": ("task", "explicit", 0.0, 0.0),
    "sac-env": ("task", "explicit", 0.0, 0.0),
    "sac-zero": ("zero", "explicit", 0.0, 0.0),
    "sero": ("sero", "explicit", LAMBDA, C),
    "sero-oc": ("sero", "own", LAMBDA, C),
    "sero-aux": ("sero", "explicit", LAMBDA, 0.0),
    "sero-upc": ("sero", "explicit", 0.0, C),
}


@pytest.mark.parametrize("method", sorted(EXPECTED_CONFIG))
def test_method_config(method: str) -> None:
    config = method_config(method, LAMBDA, C)
    assert (config.reward, config.criterion, config.aux_coef, config.upc_coef) == EXPECTED_CONFIG[method]
    assert config.divergence == "sampled" and config.uncertainty_threshold == 0.4
    assert (config.gamma, config.tau, config.policy_lr, config.critic_lr, config.alpha_lr, config.batch_size) == \
        (0.99, 0.005, 3e-4, 3e-4, 3e-5, 256)
    overridden = method_config(method, LAMBDA, C, divergence="kl", batch_size=32)
    assert overridden.divergence == "kl" and overridden.batch_size == 32


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="unknown method 'sero-x'"):
        method_config("sero-x", 1.0, 1.0)
    for bad in (dict(reward="env"), dict(criterion="implicit"), dict(divergence="js"), dict(aux_coef=-1.0),
                dict(uncertainty_threshold=1.5)):
        with pytest.raises(ValueError):
            LearnerConfig(**bad)
    policy, critic = GaussianPolicy(3, 2, 16), TwinCritic(3, 2, 16)
    with pytest.raises(ValueError, match="pi_org"):
        Learner(policy, critic, method_config("sero", LAMBDA, C))
    learner = Learner(policy, critic, method_config("sero-aux", LAMBDA, C))
    with pytest.raises(ValueError, match="pi_org"):
        learner.set_config(upc_coef=0.5)
    learner.set_config(aux_coef=1.0, uncertainty_threshold=0.3)
    assert learner.config.aux_coef == 1.0 and learner.config.uncertainty_threshold == 0.3


# -- divergences -----------------------------------------------------------------------------

def test_gaussian_kl_closed_form_on_hand_numbers() -> None:
    # KL(N(0,1) || N(1,2^2)) = log 2 + (1 + 1) / 8 - 1/2
    kl = gaussian_kl(_t([[0.0]]), _t([[0.0]]), _t([[1.0]]), _t([[math.log(2.0)]]))
    assert kl.shape == (1,) and kl.item() == pytest.approx(math.log(2) + 0.25 - 0.5, abs=1e-6)
    # Two dims sum: the second, KL(N(1, e^-1 ^2) || N(1, 1)) = 1 + e^-2/2 - 1/2
    kl2 = gaussian_kl(_t([0.0, 1.0]), _t([0.0, -1.0]), _t([1.0, 1.0]), _t([math.log(2.0), 0.0]))
    assert kl2.item() == pytest.approx(math.log(2) - 0.25 + 1 + math.exp(-2) / 2 - 0.5, abs=1e-6)
    same = gaussian_kl(_t([0.3, -2.0]), _t([0.1, -0.5]), _t([0.3, -2.0]), _t([0.1, -0.5]))
    assert same.item() == pytest.approx(0.0, abs=1e-7)


def test_gaussian_kl_equals_torch_distributions() -> None:
    g = torch.Generator().manual_seed(1)
    mean, mean_org = torch.randn(7, 4, generator=g), torch.randn(7, 4, generator=g)
    log_std, log_std_org = torch.randn(7, 4, generator=g) * 0.7, torch.randn(7, 4, generator=g) * 0.7
    expected = kl_divergence(Normal(mean, log_std.exp()), Normal(mean_org, log_std_org.exp())).sum(-1)
    assert torch.allclose(gaussian_kl(mean, log_std, mean_org, log_std_org), expected, rtol=1e-5, atol=1e-6)
    assert (gaussian_kl(mean, log_std, mean_org, log_std_org) >= 0).all()


LOW, HIGH = [-1.0, -2.0, 0.0], [1.0, 0.5, 3.0]   # asymmetric bounds: scale and bias both matter


def _policy(seed: int, p: float = 0.0, obs_size: int = 4, hidden: int = 32) -> GaussianPolicy:
    torch.manual_seed(seed)
    return GaussianPolicy(obs_size, 3, hidden, p, _t(LOW), _t(HIGH))


def _squashed(mean: torch.Tensor, log_std: torch.Tensor) -> TransformedDistribution:
    low, high = _t(LOW), _t(HIGH)
    return TransformedDistribution(Normal(mean, log_std.exp()),
                                   [TanhTransform(), AffineTransform((high + low) / 2, (high - low) / 2)])


def test_log_prob_equals_torch_transformed_distribution() -> None:
    policy = _policy(0)
    g = torch.Generator().manual_seed(2)
    mean = torch.randn(64, 3, generator=g)
    log_std = torch.randn(64, 3, generator=g) * 0.5 - 0.5
    pre_tanh = (mean + log_std.exp() * torch.randn(64, 3, generator=g)).clamp(-3, 3)
    action = policy.squash(pre_tanh)
    assert ((action >= _t(LOW)) & (action <= _t(HIGH))).all()
    expected = _squashed(mean, log_std).log_prob(action).sum(-1)
    assert torch.allclose(policy.log_prob(pre_tanh, mean, log_std), expected, rtol=1e-4, atol=1e-3)


def test_log_prob_stays_finite_for_large_pre_tanh() -> None:
    policy = _policy(0)
    mean, log_std = torch.zeros(4, 3), torch.zeros(4, 3)
    pre_tanh = _t([[20.0, -20.0, 30.0], [-50.0, 50.0, 80.0], [1e3, -1e3, 40.0], [0.0, 0.0, 0.0]]).requires_grad_()
    log_prob = policy.log_prob(pre_tanh, mean, log_std)
    log_prob.sum().backward()
    assert torch.isfinite(log_prob).all() and torch.isfinite(pre_tanh.grad).all()
    # log(1 - tanh(u)^2) -> log 4 - 2|u| for large |u|
    u = pre_tanh.detach()
    asymptotic = (-0.5 * u ** 2 - 0.5 * math.log(2 * math.pi) - (math.log(4) - 2 * u.abs())
                  - torch.log((_t(HIGH) - _t(LOW)) / 2)).sum(-1)
    assert torch.allclose(log_prob[:3].detach(), asymptotic[:3], rtol=1e-6)
    # The Jacobian term is symmetric in u.
    assert policy.log_prob(_t([[7.0, 7.0, 7.0]]), mean[:1], log_std[:1]).item() == pytest.approx(
        policy.log_prob(_t([[-7.0, -7.0, -7.0]]), mean[:1], log_std[:1]).item(), rel=1e-6)


def test_sample_and_act() -> None:
    policy = _policy(1, p=0.1)
    obs = torch.randn(500, 4)
    torch.manual_seed(0)
    action, log_prob, pre_tanh, mean, log_std = policy.sample(obs)
    assert action.shape == (500, 3) and log_prob.shape == (500,)
    assert torch.equal(action, policy.squash(pre_tanh))
    assert torch.allclose(log_prob, policy.log_prob(pre_tanh, mean, log_std))
    assert ((action >= _t(LOW)) & (action <= _t(HIGH))).all()
    assert (log_std >= LOG_STD_MIN).all() and (log_std <= LOG_STD_MAX).all()
    # The noise is standard normal in the pre-tanh space.
    noise = (pre_tanh - mean) / log_std.exp()
    assert abs(noise.mean().item()) < 0.1 and abs(noise.std().item() - 1) < 0.1
    # act: squashed mean when deterministic (same dropout draw), a sample otherwise.
    torch.manual_seed(5)
    mean_a, _ = policy.distribution(obs[0])
    torch.manual_seed(5)
    assert torch.equal(policy.act(obs[0], deterministic=True), policy.squash(mean_a))
    deterministic_p0 = _policy(1, p=0.0)
    assert torch.equal(deterministic_p0.act(obs[0], True), deterministic_p0.act(obs[0], True))
    assert not torch.equal(deterministic_p0.act(obs[0], False), deterministic_p0.act(obs[0], False))


def test_log_std_is_clamped() -> None:
    policy = _policy(2)
    with torch.no_grad():
        policy.heads.bias[3:] = 100.0
    assert (policy.distribution(torch.randn(2, 4))[1] == LOG_STD_MAX).all()
    with torch.no_grad():
        policy.heads.bias[3:] = -100.0
    assert (policy.distribution(torch.randn(2, 4))[1] == LOG_STD_MIN).all()


def _pair_for_divergence() -> tuple[GaussianPolicy, GaussianPolicy]:
    """pi and a different pi_org without dropout, so their distributions are deterministic."""
    policy, policy_org = _policy(3), _policy(4)
    with torch.no_grad():   # moderate spreads, so the Monte Carlo estimates below converge fast
        policy.heads.bias[3:] = -0.5
        policy_org.heads.bias[3:] = -1.0
    return policy, policy_org


def test_sampled_divergence_is_minus_log_pi_of_an_action_of_pi_org() -> None:
    policy, policy_org = _pair_for_divergence()
    obs = torch.randn(32, 4)
    mean, log_std = policy.distribution(obs)
    torch.manual_seed(8)
    divergence = upc_divergence(policy, policy_org, obs, mean, log_std, "sampled")
    # Same random stream: the one normal draw of pi_org's action.
    torch.manual_seed(8)
    mean_org, log_std_org = policy_org.distribution(obs)
    a_org = policy_org.squash(mean_org + log_std_org.exp() * torch.randn_like(mean_org))
    expected = -_squashed(mean, log_std).log_prob(a_org).sum(-1)
    assert divergence.shape == (32,)
    assert torch.allclose(divergence, expected.detach(), rtol=1e-4, atol=1e-3)


def test_sampled_divergence_expectation_is_the_cross_entropy() -> None:
    """E_{a~pi_org}[-log pi(a|s)] = H(N_org, N) + E[log|d a/d u|] with u ~ N_org (Gauss-Hermite)."""
    policy, policy_org = _pair_for_divergence()
    samples = 20_000
    obs = torch.randn(1, 4).expand(samples, 4)
    with torch.no_grad():
        mean, log_std = policy.distribution(obs)
        torch.manual_seed(0)
        divergence = upc_divergence(policy, policy_org, obs, mean, log_std, "sampled")
        m, s = mean[0].double(), log_std[0].exp().double()
        mo, lso = policy_org.distribution(obs[:1])
        mo, so = mo[0].double(), lso[0].exp().double()
    cross_entropy = 0.5 * torch.log(2 * math.pi * s ** 2) + (so ** 2 + (mo - m) ** 2) / (2 * s ** 2)
    nodes, weights = np.polynomial.hermite_e.hermegauss(120)
    u = mo.numpy()[:, None] + so.numpy()[:, None] * nodes[None, :]
    log_jacobian = np.log1p(-np.tanh(u) ** 2) @ weights / math.sqrt(2 * math.pi)
    log_scale = np.log((np.array(HIGH) - np.array(LOW)) / 2)
    expected = float(cross_entropy.sum() + log_jacobian.sum() + log_scale.sum())
    standard_error = divergence.std().item() / math.sqrt(samples)
    assert divergence.mean().item() == pytest.approx(expected, abs=5 * standard_error)


def test_kl_divergence_option_and_its_squashed_monte_carlo() -> None:
    policy, policy_org = _pair_for_divergence()
    obs = torch.randn(16, 4)
    with torch.no_grad():
        mean, log_std = policy.distribution(obs)
        mean_org, log_std_org = policy_org.distribution(obs)
    kl = upc_divergence(policy, policy_org, obs, mean, log_std, "kl")
    assert torch.allclose(kl, gaussian_kl(mean, log_std, mean_org, log_std_org))
    # tanh is a bijection: the Gaussian KL is also the KL of the squashed policies.
    samples = 20_000
    m, ls, mo, lso = (x[:1].expand(samples, 3) for x in (mean, log_std, mean_org, log_std_org))
    torch.manual_seed(1)
    u = m + ls.exp() * torch.randn(samples, 3)
    log_ratio = policy.log_prob(u, m, ls) - policy_org.log_prob(u, mo, lso)
    standard_error = log_ratio.std().item() / math.sqrt(samples)
    assert log_ratio.mean().item() == pytest.approx(kl[0].item(), abs=5 * standard_error)


@pytest.mark.parametrize("kind", ["sampled", "kl"])
def test_divergence_gradient_reaches_pi_only(kind: str) -> None:
    policy, policy_org = _pair_for_divergence()
    obs = torch.randn(8, 4)
    mean, log_std = policy.distribution(obs)
    upc_divergence(policy, policy_org, obs, mean, log_std, kind).sum().backward()
    assert all(p.grad is None for p in policy_org.parameters())
    assert policy.heads.weight.grad is not None and policy.heads.weight.grad.abs().sum() > 0


# -- the UPC weight c (1 - d^u(s)) ---------------------------------------------------------------

def _policy_gradients(kind: str, c: float, d_u: float | list[float], seed: int = 0) -> dict[str, list[torch.Tensor]]:
    """Gradients of one Learner.update (they stay in .grad after the step) from fixed networks."""
    torch.manual_seed(100)
    policy = GaussianPolicy(4, 2, 32, dropout_p=0.0)
    critic = TwinCritic(4, 2, 32)
    policy_org = GaussianPolicy(4, 2, 32, dropout_p=0.0)   # a different policy: D > 0
    config = method_config("sero", 1.0, c, divergence=kind, batch_size=8)
    learner = Learner(policy, critic, config, policy_org)
    d = [d_u] * 8 if isinstance(d_u, float) else d_u
    batch = _batch(8, obs_size=4, seed=3, uncertainty=d, next_uncertainty=[0.5] * 8,
                   task_reward=[1.0] * 8, in_distribution=[1.0, 0.0] * 4)
    torch.manual_seed(seed)
    learner.update(batch)
    return {"policy": [p.grad.clone() for p in policy.parameters()],
            "critic": [p.grad.clone() for p in critic.parameters()],
            "alpha": [learner.log_alpha.grad.clone()]}


@pytest.mark.parametrize("kind", ["sampled", "kl"])
def test_upc_term_scales_with_c_times_one_minus_du(kind: str) -> None:
    base = _policy_gradients(kind, 0.0, 0.0)["policy"]
    full = [g - b for g, b in zip(_policy_gradients(kind, 0.5, 0.0)["policy"], base)]
    assert sum(x.abs().sum() for x in full) > 1e-3   # the UPC term does move the policy
    for c, d_u in ((0.5, 0.5), (0.5, 0.75), (1.0, 0.0), (0.3, 0.2)):
        upc = [g - b for g, b in zip(_policy_gradients(kind, c, d_u)["policy"], base)]
        factor = (c * (1 - d_u)) / 0.5
        for got, ref in zip(upc, full):
            assert torch.allclose(got, factor * ref, rtol=1e-3, atol=1e-6), (c, d_u)


@pytest.mark.parametrize("kind", ["sampled", "kl"])
def test_upc_has_no_effect_where_du_is_one(kind: str) -> None:
    without = _policy_gradients(kind, 0.0, 0.0)
    certain_ood = _policy_gradients(kind, 0.5, 1.0)
    for part in ("policy", "critic", "alpha"):
        for a, b in zip(without[part], certain_ood[part]):
            assert torch.allclose(a, b, rtol=0, atol=1e-7), part
    # UPC never touches the critic or the temperature, whatever its weight.
    with_upc = _policy_gradients(kind, 0.5, 0.0)
    for part in ("critic", "alpha"):
        for a, b in zip(without[part], with_upc[part]):
            assert torch.equal(a, b), part


def test_upc_weight_is_per_state() -> None:
    """Mixed d^u: each state's consolidation counts with its own (1 - d^u)."""
    base = _policy_gradients("kl", 0.0, 0.0)["policy"]
    def upc(d):
        return [g - b for g, b in zip(_policy_gradients("kl", 0.5, d)["policy"], base)]
    first_half = upc([0.0] * 4 + [1.0] * 4)
    second_half = upc([1.0] * 4 + [0.0] * 4)
    everything = upc([0.0] * 8)
    for a, b, total in zip(first_half, second_half, everything):
        assert torch.allclose(a + b, total, rtol=1e-3, atol=1e-6)
    assert not torch.allclose(first_half[-1], second_half[-1])


# -- the critic target and one update -------------------------------------------------------------

def _learner(config: LearnerConfig, seed: int = 0) -> Learner:
    torch.manual_seed(seed)
    learner = Learner(GaussianPolicy(3, 2, 32, 0.1), TwinCritic(3, 2, 32), config)
    # The target critic starts as a copy; moved off it, a target read from the online
    # critic by mistake shows.
    with torch.no_grad():
        for parameter in learner.target_critic.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return learner


def _target_from_gradient(learner: Learner, batch: Batch) -> tuple[torch.Tensor, dict]:
    """q_target of a one-transition update, read off the critics' output-bias gradients.

    critic_loss = sum_k (q_k - y)^2 for B = 1, so d loss / d b3_k = 2 (q_k - y).
    """
    with torch.no_grad():
        q_before = learner.critic(batch.obs, batch.action)[:, 0]
    torch.manual_seed(77)
    losses = learner.update(batch)
    gradient = _output_bias_gradients(learner.critic)
    return q_before - gradient / 2, losses


def _expected_target(learner: Learner, batch: Batch, reward: float, gamma: float) -> tuple[float, float]:
    """r + gamma (1 - done) (min_k Q'_k(s', a') - alpha log pi(a'|s')), a' from the update's random stream."""
    torch.manual_seed(77)
    with torch.no_grad():
        next_action, next_log_prob, *_ = learner.policy.sample(batch.next_obs)
        next_q = learner.target_critic(batch.next_obs, next_action).min(dim=0).values
        soft = (next_q - learner.alpha * next_log_prob).item()
    return reward + gamma * (1 - batch.terminated.item()) * soft, soft


def test_termination_cuts_the_target_and_truncation_bootstraps() -> None:
    config = method_config("sac", 0.0, 0.0, gamma=0.9, initial_alpha=0.5, batch_size=1)
    terminated = _batch(1, task_reward=[2.5], terminated=[1.0], seed=1)
    continuing = _batch(1, task_reward=[2.5], terminated=[0.0], seed=1)   # a truncation is stored like this
    for batch, bootstraps in ((terminated, False), (continuing, True)):
        learner = _learner(config)
        expected, soft = _expected_target(learner, batch, 2.5, 0.9)
        target, _ = _target_from_gradient(learner, batch)
        assert torch.allclose(target, torch.full((2,), expected), atol=1e-4), (target, expected)
        assert abs(soft) > 0.05   # the bootstrap term is not negligible, so the check means something
        if bootstraps:
            assert expected != pytest.approx(2.5)
        else:
            assert expected == 2.5


def test_terminal_target_ignores_the_next_state() -> None:
    config = method_config("sac", 0.0, 0.0, gamma=0.9, batch_size=1)
    a = _batch(1, task_reward=[-1.0], terminated=[1.0], seed=2)
    b = Batch(**{**a.__dict__, "next_obs": a.next_obs + 10.0})
    target_a, _ = _target_from_gradient(_learner(config), a)
    target_b, _ = _target_from_gradient(_learner(config), b)
    assert torch.allclose(target_a, torch.full((2,), -1.0), atol=1e-5)
    assert torch.allclose(target_b, torch.full((2,), -1.0), atol=1e-5)


def test_target_uses_the_sero_reward() -> None:
    policy_org = GaussianPolicy(3, 2, 32, 0.1)
    config = method_config("sero", LAMBDA, C, gamma=0.99, batch_size=1)
    batch = _batch(1, task_reward=[4.0], terminated=[0.0], in_distribution=[0.0], uncertainty=[0.9],
                   next_uncertainty=[0.8], seed=4)
    torch.manual_seed(0)
    learner = Learner(GaussianPolicy(3, 2, 32, 0.1), TwinCritic(3, 2, 32), config, policy_org)
    expected, _ = _expected_target(learner, batch, -LAMBDA * 0.8, 0.99)
    target, losses = _target_from_gradient(learner, batch)
    assert torch.allclose(target, torch.full((2,), expected), atol=1e-4)
    assert losses["reward_mean"] == pytest.approx(-2.4)


def test_update_moves_target_by_polyak_and_tunes_alpha() -> None:
    # alpha = 0.2: with alpha = 1 a loss written with alpha instead of log alpha has the
    # same gradient.
    config = method_config("sac", 0.0, 0.0, tau=0.1, batch_size=1, initial_alpha=0.2)
    learner = _learner(config)
    target_before = [p.clone() for p in learner.target_critic.parameters()]
    batch = _batch(1, task_reward=[1.0], seed=5)
    torch.manual_seed(77)
    learner.policy.sample(batch.next_obs)              # the update's first draw: a'
    _, log_prob, *_ = learner.policy.sample(batch.obs)  # its second: the policy's action
    torch.manual_seed(77)
    losses = learner.update(batch)
    assert learner.updates == 1
    assert all(math.isfinite(v) for v in losses.values())
    for old, new, online in zip(target_before, learner.target_critic.parameters(), learner.critic.parameters()):
        assert torch.allclose(new, 0.9 * old + 0.1 * online, atol=1e-6)
        assert not new.requires_grad
    # d alpha_loss / d log_alpha = -(log pi + target entropy), target entropy -|A| = -2.
    assert learner.target_entropy == -2.0
    assert learner.log_alpha.grad.item() == pytest.approx(-(log_prob.item() - 2.0), rel=1e-4)


def test_each_part_has_its_learning_rate() -> None:
    learner = _learner(method_config("sac", 0.0, 0.0))
    critic_group, policy_group, alpha_group = learner.optimizer.param_groups
    assert critic_group["params"] == list(learner.critic.parameters()) and critic_group["lr"] == 3e-4
    assert policy_group["params"] == list(learner.policy.parameters()) and policy_group["lr"] == 3e-4
    assert alpha_group["params"] == [learner.log_alpha] and alpha_group["lr"] == 3e-5


def test_policy_loss_is_alpha_log_pi_minus_the_smaller_q() -> None:
    """One transition: policy_loss = alpha log pi(a|s) - min_k Q_k(s, a), a the policy's
    reparameterised sample, Q the critic from before this step's update."""
    config = method_config("sac", 0.0, 0.0, batch_size=1, initial_alpha=0.2)
    learner = _learner(config, seed=3)
    batch = _batch(1, task_reward=[1.0], seed=6)
    torch.manual_seed(77)
    with torch.no_grad():
        learner.policy.sample(batch.next_obs)               # the update's first draw: a'
        action, log_prob, *_ = learner.policy.sample(batch.obs)
        q = learner.critic(batch.obs, action)[:, 0]
    assert abs(q[0] - q[1]) > 0.01 and abs(log_prob.item()) > 0.1   # min, mean and alpha all tell
    expected = 0.2 * log_prob.item() - min(q.tolist())
    torch.manual_seed(77)
    losses = learner.update(batch)
    assert losses["policy_loss"] == pytest.approx(expected, abs=1e-5)
    assert losses["policy_loss"] != pytest.approx(0.2 * log_prob.item() - q.mean().item(), abs=1e-3)


# -- the twin critic ------------------------------------------------------------------------------

def _critic_layers(critic: TwinCritic) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """Per critic, its layers' (weight (out, in), bias (out,)) as live parameters or views of them.

    Reads either layout the class has had: one nn.Sequential per critic (``q_networks``) or
    the twins' weights stacked on a leading dimension (``weights``/``biases``, (n, in, out)).
    """
    if hasattr(critic, "q_networks"):
        return [[(layer.weight, layer.bias) for layer in mlp if isinstance(layer, torch.nn.Linear)]
                for mlp in critic.q_networks]
    n = critic.weights[0].shape[0]
    return [[(w[k].T, b[k, 0]) for w, b in zip(critic.weights, critic.biases)] for k in range(n)]


def _output_bias_gradients(critic: TwinCritic) -> torch.Tensor:
    if hasattr(critic, "q_networks"):
        return torch.stack([mlp[-1].bias.grad.reshape(()) for mlp in critic.q_networks])
    return critic.biases[-1].grad.reshape(-1)


def test_twin_critics_are_two_independent_mlps() -> None:
    torch.manual_seed(0)
    critic = TwinCritic(5, 2, 16)
    layers = _critic_layers(critic)
    assert len(layers) == 2
    shapes = [(16, 7), (16, 16), (1, 16)]
    for (w0, b0), (w1, b1), shape in zip(layers[0], layers[1], shapes):
        assert w0.shape == w1.shape == shape and b0.shape == b1.shape == shape[:1]
        assert not torch.allclose(w0, w1)   # drawn independently
        bound = 1 / math.sqrt(shape[1])     # nn.Linear's initialisation range
        assert max(w0.abs().max(), w1.abs().max(), b0.abs().max(), b1.abs().max()) <= bound
    n_parameters = sum(p.numel() for p in critic.parameters())
    assert n_parameters == 2 * sum(w.numel() + b.numel() for w, b in layers[0])
    obs, action = torch.randn(9, 5), torch.rand(9, 2) * 2 - 1
    q = critic(obs, action)
    assert q.shape == (2, 9)
    x = torch.cat([obs, action], dim=-1)
    for k in range(2):
        (w1, b1), (w2, b2), (w3, b3) = layers[k]
        by_hand = (torch.relu(torch.relu(x @ w1.T + b1) @ w2.T + b2) @ w3.T + b3).squeeze(-1)
        assert torch.allclose(q[k], by_hand, atol=1e-6)
    assert not torch.allclose(q[0], q[1])


def test_frozen_critic_passes_gradients_to_the_action_only() -> None:
    torch.manual_seed(0)
    critic = TwinCritic(5, 2, 16)
    obs = torch.randn(4, 5)
    action = (torch.rand(4, 2) * 2 - 1).requires_grad_()
    q = critic(obs, action, frozen=True)
    assert torch.equal(q, critic(obs, action).detach())
    q.min(dim=0).values.sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert all(p.grad is None for p in critic.parameters())
    critic(obs, action.detach()).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


# -- learning on a tiny deterministic problem -------------------------------------------------------

@pytest.mark.parametrize("bf16_matmuls", [False, True])
def test_updates_fit_the_critic_and_improve_the_policy(bf16_matmuls: bool) -> None:
    """A contextual bandit: r = 1 - (a - 0.5 s_0)^2 - (a_1 + 0.3)^2, every step terminal (target = r).

    Measured with this set-up for seeds 0-4 (data and network seed alike): the critic loss of the
    last 20 updates is 0.6-0.9 % of the first 10's, and the deterministic action's mean error falls
    from 0.21-0.30 to 0.025-0.057 (a ratio of 0.10-0.28); with bf16_matmuls 0.6-0.9 % and
    0.11-0.28 (0.028-0.058). The thresholds (5 %, 0.5) leave room.
    """
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(3, 2, 512)
    for _ in range(512):
        s = rng.uniform(-1, 1, 3).astype(np.float32)
        a = rng.uniform(-1, 1, 2).astype(np.float32)
        r = 1.0 - (a[0] - 0.5 * s[0]) ** 2 - (a[1] + 0.3) ** 2
        replay.add(s, a, s, float(r), True, True, 0.0, 0.0)
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, 64, 0.0)
    learner = Learner(policy, TwinCritic(3, 2, 64),
                      method_config("sac", 0.0, 0.0, critic_lr=1e-3, policy_lr=1e-3, initial_alpha=0.01,
                                    batch_size=64, bf16_matmuls=bf16_matmuls))
    probe = torch.from_numpy(rng.uniform(-1, 1, (256, 3)).astype(np.float32))
    wanted = torch.stack([0.5 * probe[:, 0], torch.full((256,), -0.3)], dim=1)

    def action_error() -> float:
        return (policy.act(probe, deterministic=True) - wanted).abs().mean().item()

    error_before = action_error()
    losses = [learner.update(replay.sample(64, rng))["critic_loss"] for _ in range(400)]
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert end < 0.05 * start, (start, end)
    assert action_error() < 0.5 * error_before, (error_before, action_error())


def test_bf16_matmuls_round_the_hidden_products_only() -> None:
    """The same update in float32 and with bf16 hidden products: losses agree to bf16's
    precision but not exactly, and the outputs (Q values, policy heads) stay float32."""
    batch = _batch(64, task_reward=np.linspace(-1, 1, 64).tolist(), seed=8)
    losses = {}
    for bf16 in (False, True):
        learner = _learner(method_config("sac", 0.0, 0.0, batch_size=64, bf16_matmuls=bf16))
        torch.manual_seed(77)
        losses[bf16] = learner.update(batch)
    for name in ("critic_loss", "policy_loss", "alpha_loss"):
        assert losses[True][name] == pytest.approx(losses[False][name], rel=2e-2, abs=1e-3), name
    assert losses[True]["critic_loss"] != losses[False]["critic_loss"]
    policy, critic = GaussianPolicy(3, 2, 32, 0.1), TwinCritic(3, 2, 32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hidden = policy.encoder.fc1(batch.obs)
        mean, log_std = policy.distribution(batch.obs)
        q = critic(batch.obs, batch.action)
    assert hidden.dtype == torch.bfloat16
    assert mean.dtype == log_std.dtype == q.dtype == torch.float32
