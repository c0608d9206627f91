"""Derivation tests for the squashed Gaussian policy and the critics."""

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import (
    AffineTransform,
    Independent,
    Normal,
    TanhTransform,
    TransformedDistribution,
)

from rlteach.errors import RLTeachError
from rlteach.nets.critics import DeterministicActor, QCritic, TwinQ
from rlteach.nets.gaussian import (
    SquashedGaussianPolicy,
    scale_action,
    scale_log_prob,
    squashed_gaussian_log_prob,
    tanh_log_det_jacobian,
)
from rlteach.nets.noisy import NoisyLinear


def naive_log_prob(u, mu, log_std):
    normal = Normal(mu, log_std.exp()).log_prob(u).sum(-1)
    return normal - torch.log(1 - torch.tanh(u) ** 2).sum(-1)


def random_inputs(seed, B=7, D=3, scale=2.0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    u = scale * torch.randn(B, D, generator=g, dtype=dtype)
    mu = torch.randn(B, D, generator=g, dtype=dtype)
    log_std = 0.5 * torch.randn(B, D, generator=g, dtype=dtype)
    return u, mu, log_std


# -- the stable log-probability -------------------------------------------


def test_eq_tanh_log_prob_hand_case():
    # D = 1, u = mu = 0, sigma = 1: log N(0; 0, 1) - log(1 - 0)
    zero = torch.zeros(1, 1)
    out = squashed_gaussian_log_prob(zero, zero, zero)
    np.testing.assert_allclose(out.numpy(), [-0.5 * math.log(2 * math.pi)])
    # log(1 - tanh^2 u) at u = 1 by hand
    u = torch.tensor([1.0], dtype=torch.float64)
    expected = math.log(1 - math.tanh(1.0) ** 2)
    np.testing.assert_allclose(tanh_log_det_jacobian(u).item(), expected)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 16), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_eq_tanh_log_prob_equals_naive_formula(B, D, seed):
    u, mu, log_std = random_inputs(seed, B, D)
    stable = squashed_gaussian_log_prob(u, mu, log_std)
    assert stable.shape == (B,)
    torch.testing.assert_close(stable, naive_log_prob(u, mu, log_std))


def test_eq_tanh_log_prob_matches_torch_distributions():
    u, mu, log_std = random_inputs(1, B=64, D=4)
    dist = TransformedDistribution(
        Independent(Normal(mu, log_std.exp()), 1), [TanhTransform()]
    )
    expected = dist.log_prob(torch.tanh(u))
    torch.testing.assert_close(
        squashed_gaussian_log_prob(u, mu, log_std), expected
    )


def test_eq_tanh_log_prob_finite_for_large_u():
    for dtype in (torch.float32, torch.float64):
        u = torch.tensor([[50.0, -50.0], [20.0, 0.3]], dtype=dtype)
        u.requires_grad_(True)
        mu = torch.zeros_like(u)
        log_std = torch.zeros_like(u)
        out = squashed_gaussian_log_prob(u, mu, log_std)
        assert torch.isfinite(out).all()
        out.sum().backward()
        assert torch.isfinite(u.grad).all()
        # log(1 - tanh^2 u) ~ 2 log 2 - 2|u| for large |u|
        expected0 = (
            -0.5 * 2 * 50.0**2
            - math.log(2 * math.pi)
            - 2 * (2 * math.log(2) - 2 * 50.0)
        )
        np.testing.assert_allclose(out[0].item(), expected0, rtol=1e-6)
    # the naive formula fails exactly there
    naive = naive_log_prob(u.detach(), mu, log_std)
    assert not torch.isfinite(naive[0])


def test_eq_tanh_log_prob_integrates_to_one():
    # D = 1: integrate pi(a) over a in (-1, 1) on a fine grid
    a = torch.linspace(-1, 1, 400_001, dtype=torch.float64)[1:-1]
    u = torch.atanh(a).unsqueeze(1)
    for m, s in [(0.0, 0.0), (0.7, -0.5), (-1.5, 0.4)]:
        mu = torch.full_like(u, m)
        log_std = torch.full_like(u, s)
        density = squashed_gaussian_log_prob(u, mu, log_std).exp()
        total = torch.trapezoid(density, a).item()
        assert abs(total - 1.0) < 1e-3


def test_eq_tanh_log_prob_rejects_bad_shapes():
    with pytest.raises(RLTeachError, match="B, D"):
        squashed_gaussian_log_prob(
            torch.zeros(3), torch.zeros(3), torch.zeros(3)
        )


# -- rescaling to other bounds --------------------------------------------


def test_eq_tanh_log_prob_rescaled_bounds_endpoints():
    low = torch.tensor([-2.0, 0.0, 10.0])
    high = torch.tensor([2.0, 1.0, 30.0])
    a = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    out = scale_action(a, low, high)
    torch.testing.assert_close(out[0], low)
    torch.testing.assert_close(out[1], high)
    torch.testing.assert_close(out[2], (low + high) / 2)


def test_eq_tanh_log_prob_rescaled_matches_torch_distributions():
    u, mu, log_std = random_inputs(2, B=32, D=3)
    low = torch.tensor([-2.0, 0.0, 10.0], dtype=torch.float64)
    high = torch.tensor([2.0, 1.0, 30.0], dtype=torch.float64)
    dist = TransformedDistribution(
        Independent(Normal(mu, log_std.exp()), 1),
        [
            TanhTransform(),
            AffineTransform((high + low) / 2, (high - low) / 2, event_dim=1),
        ],
    )
    a_env = scale_action(torch.tanh(u), low, high)
    assert torch.all(a_env >= low) and torch.all(a_env <= high)
    log_pi = squashed_gaussian_log_prob(u, mu, log_std)
    torch.testing.assert_close(
        scale_log_prob(log_pi, low, high), dist.log_prob(a_env)
    )


def test_eq_tanh_log_prob_rescaled_unit_box_is_identity():
    log_pi = torch.randn(5)
    one = torch.ones(2)
    torch.testing.assert_close(scale_log_prob(log_pi, -one, one), log_pi)


# -- the policy network ---------------------------------------------------


def test_policy_shapes_bounds_and_log_prob():
    torch.manual_seed(0)
    pi = SquashedGaussianPolicy(obs_dim=5, act_dim=2)
    obs = torch.randn(11, 5)
    action, log_pi = pi(obs)
    assert action.shape == (11, 2) and log_pi.shape == (11,)
    assert torch.all(action.abs() <= 1)
    mu, log_std = pi.distribution_params(obs)
    det_action, det_log_pi = pi(obs, deterministic=True)
    torch.testing.assert_close(det_action, torch.tanh(mu))
    torch.testing.assert_close(
        det_log_pi, squashed_gaussian_log_prob(mu, mu, log_std)
    )
    # the stochastic log_pi is the density of the action it returned
    torch.manual_seed(1)
    action, log_pi = pi(obs)
    torch.manual_seed(1)
    u = mu + log_std.exp() * torch.randn_like(mu)
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(
        log_pi, squashed_gaussian_log_prob(u, mu, log_std)
    )


def test_policy_architecture_is_seeds():
    pi = SquashedGaussianPolicy(obs_dim=11, act_dim=3)
    linears = [m for m in pi.modules() if isinstance(m, torch.nn.Linear)]
    shapes = [(m.in_features, m.out_features) for m in linears]
    assert shapes == [(11, 256), (256, 256), (256, 6)]


def test_policy_clamps_log_std():
    pi = SquashedGaussianPolicy(3, 2, hidden=(8,), log_std_bounds=(-5, 1))
    last = [m for m in pi.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 0.0, 100.0, -100.0]))
    _, log_std = pi.distribution_params(torch.randn(4, 3))
    assert torch.all(log_std[:, 0] == 1) and torch.all(log_std[:, 1] == -5)
    with pytest.raises(RLTeachError, match="log_std_bounds"):
        SquashedGaussianPolicy(3, 2, log_std_bounds=(2, -20))


def test_policy_is_reparameterised():
    torch.manual_seed(0)
    pi = SquashedGaussianPolicy(4, 2, hidden=(16, 16))
    action, log_pi = pi(torch.randn(8, 4))
    (action.sum() + log_pi.sum()).backward()
    grads = [p.grad for p in pi.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_policy_noisy_uses_noisy_linear():
    torch.manual_seed(0)
    pi = SquashedGaussianPolicy(4, 2, hidden=(16, 16), noisy=True)
    noisy = [m for m in pi.modules() if isinstance(m, NoisyLinear)]
    assert len(noisy) == 3
    obs = torch.randn(5, 4)
    a1, _ = pi(obs, deterministic=True)
    pi.reset_noise()
    a2, _ = pi(obs, deterministic=True)
    assert not torch.allclose(a1, a2)
    pi.eval()  # mean weights: no noise
    a3, _ = pi(obs, deterministic=True)
    pi.reset_noise()
    a4, _ = pi(obs, deterministic=True)
    torch.testing.assert_close(a3, a4)


# -- critics and the deterministic actor ----------------------------------


def test_twin_q_shapes_and_independence():
    torch.manual_seed(0)
    q = TwinQ(obs_dim=5, act_dim=2)
    obs, act = torch.randn(9, 5), torch.rand(9, 2) * 2 - 1
    q1, q2 = q(obs, act)
    assert q1.shape == (9,) and q2.shape == (9,)
    assert not torch.allclose(q1, q2)
    torch.testing.assert_close(q1, q.q1(obs, act))
    linears = [m for m in q.q1.modules() if isinstance(m, torch.nn.Linear)]
    shapes = [(m.in_features, m.out_features) for m in linears]
    assert shapes == [(7, 256), (256, 256), (256, 1)]
    target = copy.deepcopy(q)
    t1, t2 = target(obs, act)
    torch.testing.assert_close((t1, t2), (q1, q2))


def test_twin_q_noisy():
    torch.manual_seed(0)
    q = TwinQ(3, 1, hidden=(8, 8), noisy=True)
    assert sum(isinstance(m, NoisyLinear) for m in q.modules()) == 6
    obs, act = torch.randn(4, 3), torch.zeros(4, 1)
    before = q(obs, act)[0]
    q.reset_noise()
    assert not torch.allclose(before, q(obs, act)[0])
    critic = QCritic(3, 1, hidden=(8,))
    assert critic(obs, act).shape == (4,)


def test_deterministic_actor_bounds_and_shape():
    torch.manual_seed(0)
    actor = DeterministicActor(4, 3)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(50)
    out = actor(torch.randn(6, 4))
    assert out.shape == (6, 3) and torch.all(out.abs() <= 1)
    linears = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    shapes = [(m.in_features, m.out_features) for m in linears]
    assert shapes == [(4, 256), (256, 256), (256, 3)]
