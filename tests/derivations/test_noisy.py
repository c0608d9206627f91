"""NoisyLinear: factorised Gaussian noise (label eq-noisy-linear)."""

import math

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from rlteach.errors import RLTeachError
from rlteach.nets import NoisyLinear, scale_noise


def _layer(p=5, q=3, seed=0, sigma0=0.5):
    torch.manual_seed(seed)
    return NoisyLinear(p, q, sigma0=sigma0)


def test_eq_noisy_linear_f_hand_case():
    eps = torch.tensor([-4.0, -0.25, 0.0, 0.25, 9.0])
    expected = torch.tensor([-2.0, -0.5, 0.0, 0.5, 3.0])
    torch.testing.assert_close(scale_noise(eps), expected)


def test_eq_noisy_linear_init_bounds():
    p, q, sigma0 = 400, 300, 0.5
    layer = _layer(p, q, sigma0=sigma0)
    bound = 1 / math.sqrt(p)
    for mu in (layer.weight_mu, layer.bias_mu):
        assert mu.abs().max() <= bound
        # U(-b, b) has std b / sqrt(3): the init really spans the interval
        assert abs(mu.std().item() - bound / math.sqrt(3)) < 0.1 * bound
    for sigma in (layer.weight_sigma, layer.bias_sigma):
        torch.testing.assert_close(
            sigma, torch.full_like(sigma, sigma0 / math.sqrt(p))
        )


def test_eq_noisy_linear_sigma_zero_is_linear():
    layer = _layer()
    with torch.no_grad():
        layer.weight_sigma.zero_()
        layer.bias_sigma.zero_()
    linear = nn.Linear(5, 3)
    with torch.no_grad():
        linear.weight.copy_(layer.weight_mu)
        linear.bias.copy_(layer.bias_mu)
    x = torch.randn(7, 5)
    layer.train()
    torch.testing.assert_close(layer(x), linear(x))
    layer.reset_noise()
    torch.testing.assert_close(layer(x), linear(x))


def test_eq_noisy_linear_train_matches_explicit_weights():
    layer = _layer(6, 4).train()
    x = torch.randn(10, 6)
    w = layer.weight_mu + layer.weight_sigma * layer.weight_epsilon
    b = layer.bias_mu + layer.bias_sigma * layer.bias_epsilon
    torch.testing.assert_close(layer(x), F.linear(x, w, b))


def test_eq_noisy_linear_factorisation_from_generator():
    layer = _layer(6, 4)
    layer.reset_noise(torch.Generator().manual_seed(11))
    g = torch.Generator().manual_seed(11)
    eps_in = torch.randn(6, generator=g)
    eps_out = torch.randn(4, generator=g)
    expected_w = torch.outer(scale_noise(eps_out), scale_noise(eps_in))
    torch.testing.assert_close(layer.weight_epsilon, expected_w)
    torch.testing.assert_close(layer.bias_epsilon, scale_noise(eps_out))
    assert torch.linalg.matrix_rank(layer.weight_epsilon) == 1


def test_eq_noisy_linear_eval_is_mean_and_deterministic():
    layer = _layer().eval()
    x = torch.randn(8, 5)
    mean = F.linear(x, layer.weight_mu, layer.bias_mu)
    first = layer(x)
    layer.reset_noise()
    torch.testing.assert_close(layer(x), first)
    torch.testing.assert_close(first, mean)


def test_eq_noisy_linear_train_changes_after_reset():
    layer = _layer().train()
    x = torch.randn(8, 5)
    before = layer(x)
    torch.testing.assert_close(layer(x), before)  # noise is held fixed
    layer.reset_noise()
    assert not torch.allclose(layer(x), before)


def test_eq_noisy_linear_gradients_reach_mu_and_sigma():
    layer = _layer().train()
    x = torch.randn(8, 5)
    upstream = torch.randn(8, 3)
    (layer(x) * upstream).sum().backward()
    for p in (
        layer.weight_mu,
        layer.weight_sigma,
        layer.bias_mu,
        layer.bias_sigma,
    ):
        assert p.grad is not None and p.grad.abs().sum() > 0
    # dL/dsigma = dL/dW * eps, elementwise, because W = mu + sigma * eps
    torch.testing.assert_close(
        layer.weight_sigma.grad, layer.weight_mu.grad * layer.weight_epsilon
    )
    torch.testing.assert_close(
        layer.bias_sigma.grad, layer.bias_mu.grad * layer.bias_epsilon
    )


def test_eq_noisy_linear_noise_is_checkpointed_buffer():
    layer = _layer().train()
    state = layer.state_dict()
    assert {"epsilon_in", "epsilon_out"} <= set(state)
    assert not any("epsilon" in n for n, _ in layer.named_parameters())
    x = torch.randn(4, 5)
    out = layer(x)
    clone = NoisyLinear(5, 3)
    clone.load_state_dict(state)
    torch.testing.assert_close(clone(x), out)


def test_eq_noisy_linear_bad_sizes():
    with pytest.raises(RLTeachError, match="positive sizes"):
        NoisyLinear(0, 3)
