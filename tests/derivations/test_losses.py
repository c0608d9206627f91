"""Tests of rlteach.losses: Bellman, categorical and actor-critic losses."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlteach import losses, targets
from rlteach.errors import RLTeachError
from rlteach.losses import (
    bellman_loss,
    categorical_kl,
    categorical_loss,
    ddpg_actor_loss,
    sac_actor_loss,
    temperature_loss,
)

SETTINGS = settings(max_examples=50, deadline=None)


# ------------------------------------------------------------ bellman_loss


def test_eq_bellman_loss_hand_cases():
    q = torch.tensor([1.0, 0.0, 2.0])
    y = torch.tensor([0.5, 3.0, 2.0])  # deltas 0.5, -3, 0
    mse = bellman_loss(q, y, "mse")
    huber = bellman_loss(q, y, "huber")
    assert mse.item() == pytest.approx((0.25 + 9.0 + 0.0) / 3)
    assert huber.item() == pytest.approx((0.125 + 2.5 + 0.0) / 3)


def test_eq_bellman_loss_weighted_mean():
    q = torch.tensor([1.0, 3.0])
    y = torch.tensor([0.0, 0.0])
    w = torch.tensor([0.5, 1.0])
    loss = bellman_loss(q, y, "mse", weights=w)
    assert loss.item() == pytest.approx((0.5 * 1.0 + 1.0 * 9.0) / 2)
    ones = bellman_loss(q, y, "mse", weights=torch.ones(2))
    assert ones.item() == pytest.approx(bellman_loss(q, y, "mse").item())


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 32),
    kind=st.sampled_from(["mse", "huber"]),
)
def test_eq_bellman_loss_matches_naive_loop(seed, batch, kind):
    g = torch.Generator().manual_seed(seed)
    q = 3 * torch.randn(batch, generator=g)
    y = 3 * torch.randn(batch, generator=g)
    w = torch.rand(batch, generator=g)
    total = 0.0
    for qi, yi, wi in zip(q.tolist(), y.tolist(), w.tolist(), strict=True):
        d = qi - yi
        if kind == "mse":
            ell = d * d
        else:
            ell = 0.5 * d * d if abs(d) <= 1 else abs(d) - 0.5
        total += wi * ell
    loss = bellman_loss(q, y, kind, weights=w)
    assert loss.item() == pytest.approx(total / batch, rel=1e-5, abs=1e-6)


def test_eq_bellman_loss_huber_gradient_is_clipped_error():
    # Mnih et al. (2015) clip the error term to [-1, 1]: the Huber gradient.
    q = torch.tensor([0.0, 0.0, 0.0, 0.0], requires_grad=True)
    y = torch.tensor([0.3, -0.6, 5.0, -4.0])
    bellman_loss(q, y, "huber").backward()
    expected = torch.tensor([-0.3, 0.6, -1.0, 1.0]) / 4
    torch.testing.assert_close(q.grad, expected)


def test_eq_bellman_loss_treats_target_as_constant():
    q = torch.tensor([1.0, 2.0], requires_grad=True)
    y = torch.tensor([0.0, 0.0], requires_grad=True)
    w = torch.tensor([1.0, 0.5], requires_grad=True)
    bellman_loss(q, y * 2, "mse", weights=w * 1).backward()
    assert q.grad is not None
    assert y.grad is None and w.grad is None


def test_eq_bellman_loss_rejects_unknown_kind_and_shapes():
    with pytest.raises(RLTeachError, match="'l1'"):
        bellman_loss(torch.zeros(2), torch.zeros(2), "l1")
    with pytest.raises(RLTeachError, match="y"):
        bellman_loss(torch.zeros(2), torch.zeros(2, 1), "mse")
    with pytest.raises(RLTeachError, match="weights"):
        bellman_loss(torch.zeros(2), torch.zeros(2), "mse", torch.ones(3))


# -------------------------------------------------------- categorical_loss


def _probs(g, batch, n_atoms):
    p = torch.rand(batch, n_atoms, generator=g)
    return p / p.sum(dim=1, keepdim=True)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 8),
    n_atoms=st.integers(2, 11),
)
def test_eq_categorical_loss_matches_naive_loop(seed, batch, n_atoms):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(batch, n_atoms, generator=g)
    m = _probs(g, batch, n_atoms)
    w = torch.rand(batch, generator=g)
    total, kls = 0.0, []
    for i in range(batch):
        row = logits[i].tolist()
        log_z = math.log(sum(math.exp(v) for v in row))
        log_p = [v - log_z for v in row]
        ce = -sum(mj * lj for mj, lj in zip(m[i].tolist(), log_p, strict=True))
        ent = -sum(mj * math.log(mj) for mj in m[i].tolist() if mj > 0)
        total += w[i].item() * ce
        kls.append(ce - ent)
    loss = categorical_loss(logits, m, weights=w)
    assert loss.item() == pytest.approx(total / batch, rel=1e-5, abs=1e-6)
    kl = categorical_kl(logits, m)
    assert kl.shape == (batch,)
    torch.testing.assert_close(kl, torch.tensor(kls), rtol=1e-4, atol=1e-5)


def test_eq_categorical_loss_gradient_is_softmax_minus_target():
    logits = torch.tensor([[0.1, 0.5, -0.3], [1.0, 0.0, 0.0]])
    logits.requires_grad_(True)
    m = torch.tensor([[0.2, 0.3, 0.5], [0.0, 1.0, 0.0]], requires_grad=True)
    categorical_loss(logits, m).backward()
    expected = (torch.softmax(logits.detach(), dim=1) - m.detach()) / 2
    torch.testing.assert_close(logits.grad, expected)
    assert m.grad is None  # the projected target is a constant


def test_eq_categorical_loss_kl_zero_at_target_and_handles_zero_mass():
    m = torch.tensor([[0.0, 0.25, 0.75], [1.0, 0.0, 0.0]])
    logits = torch.log(m.clamp_min(1e-30))
    kl = categorical_kl(logits, m)
    assert torch.isfinite(kl).all()
    torch.testing.assert_close(kl, torch.zeros(2), atol=1e-6, rtol=0)
    other = categorical_kl(torch.zeros(2, 3), m)
    assert (other > 0).all()


def test_eq_categorical_loss_rejects_mismatched_shapes():
    with pytest.raises(RLTeachError, match="target_probs"):
        categorical_loss(torch.zeros(2, 5), torch.zeros(2, 4))
    with pytest.raises(RLTeachError, match="logits"):
        categorical_kl(torch.zeros(5), torch.zeros(5))


# ---------------------------------------------------------- sac_actor_loss


def test_eq_sac_actor_loss_hand_case():
    log_pi = torch.tensor([-1.0, 0.5])
    q1 = torch.tensor([2.0, 1.0])
    q2 = torch.tensor([3.0, -1.0])
    loss = sac_actor_loss(log_pi, q1, q2, 0.2)
    # (0.2 * -1 - 2) and (0.2 * 0.5 - (-1)); mean
    assert loss.item() == pytest.approx(((-0.2 - 2.0) + (0.1 + 1.0)) / 2)


def test_eq_sac_actor_loss_does_not_train_alpha():
    log_alpha = torch.tensor(0.0, requires_grad=True)
    log_pi = torch.tensor([-1.0, 0.5], requires_grad=True)
    q = torch.tensor([1.0, 1.0], requires_grad=True)
    sac_actor_loss(log_pi, q, q + 1, log_alpha.exp()).backward()
    assert log_alpha.grad is None
    torch.testing.assert_close(log_pi.grad, torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(q.grad, torch.tensor([-0.5, -0.5]))


def test_eq_sac_actor_loss_rejects_bad_input():
    z = torch.zeros(3)
    with pytest.raises(RLTeachError, match="alpha"):
        sac_actor_loss(z, z, z, -1.0)
    with pytest.raises(RLTeachError, match="q2"):
        sac_actor_loss(z, z, torch.zeros(3, 1), 0.2)


# -------------------------------------------------------- temperature_loss


def _alpha_after_one_step(entropy, target_entropy):
    log_alpha = torch.tensor(math.log(0.2), requires_grad=True)
    opt = torch.optim.SGD([log_alpha], lr=0.1)
    log_pi = torch.full((64,), -entropy)  # entropy estimate = -mean log_pi
    opt.zero_grad()
    temperature_loss(log_alpha, log_pi, target_entropy).backward()
    opt.step()
    return log_alpha.exp().item()


def test_eq_temperature_loss_alpha_rises_when_entropy_below_target():
    assert _alpha_after_one_step(entropy=-3.0, target_entropy=-1.0) > 0.2


def test_eq_temperature_loss_alpha_falls_when_entropy_above_target():
    assert _alpha_after_one_step(entropy=1.0, target_entropy=-1.0) < 0.2


def test_eq_temperature_loss_alpha_still_at_target():
    alpha = _alpha_after_one_step(entropy=-2.0, target_entropy=-2.0)
    assert alpha == pytest.approx(0.2, abs=1e-7)


def test_eq_temperature_loss_value_and_gradient():
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    log_pi = torch.tensor([-1.0, 2.0, 0.5], requires_grad=True)
    loss = temperature_loss(log_alpha, log_pi, -3.0)
    # mean(log_pi + target) = (-4 - 1 - 2.5) / 3 = -2.5
    assert loss.item() == pytest.approx(-(0.5 * -2.5))
    loss.backward()
    assert log_alpha.grad.item() == pytest.approx(-(0.5 * -2.5))
    assert log_pi.grad is None  # the policy is not trained by this loss


def test_eq_temperature_loss_rejects_bad_input():
    with pytest.raises(RLTeachError, match="log_alpha"):
        temperature_loss(torch.zeros(2), torch.zeros(4), -1.0)
    with pytest.raises(RLTeachError, match="target_entropy"):
        temperature_loss(torch.zeros(()), torch.zeros(4), float("nan"))


# --------------------------------------------------------- ddpg_actor_loss


def test_eq_ddpg_actor_loss_is_negative_mean_q():
    q = torch.tensor([1.0, 2.0, 6.0], requires_grad=True)
    loss = ddpg_actor_loss(q)
    assert loss.item() == pytest.approx(-3.0)
    loss.backward()
    # Descent on the loss raises every Q value.
    torch.testing.assert_close(q.grad, torch.full((3,), -1.0 / 3))


def test_eq_ddpg_actor_loss_rejects_bad_shape():
    with pytest.raises(RLTeachError, match="q"):
        ddpg_actor_loss(torch.zeros(3, 1))


def test_eq_polyak_reexported_from_losses():
    assert losses.soft_update is targets.soft_update
    assert losses.hard_update is targets.hard_update
