"""Tests of rlteach.targets: bootstrapped targets and target updates."""

import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from rlteach.errors import RLTeachError
from rlteach.targets import (
    TargetPair,
    ddpg_target,
    double_q_target,
    hard_update,
    nstep_return,
    smoothed_target_action,
    soft_q_target,
    soft_update,
    td3_target,
    td_target,
)

SETTINGS = settings(max_examples=50, deadline=None)


def _random_batch(seed, batch, n_actions):
    g = torch.Generator().manual_seed(seed)
    reward = torch.randn(batch, generator=g)
    done = (torch.rand(batch, generator=g) < 0.3).float()
    q1 = torch.randn(batch, n_actions, generator=g)
    q2 = torch.randn(batch, n_actions, generator=g)
    return g, reward, done, q1, q2


# --------------------------------------------------------------- td_target


def test_eq_td_target_hand_case():
    reward = torch.tensor([1.0, 2.0, -1.0])
    done = torch.tensor([0.0, 1.0, 0.0])
    next_q = torch.tensor([[1.0, 3.0], [5.0, 0.0], [-2.0, -4.0]])
    y = td_target(reward, done, next_q, 0.9)
    torch.testing.assert_close(y, torch.tensor([1.0 + 2.7, 2.0, -1.0 - 1.8]))


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 16),
    n_actions=st.integers(1, 6),
    gamma=st.floats(0.0, 1.0),
)
def test_eq_td_target_matches_naive_loop(seed, batch, n_actions, gamma):
    _, reward, done, next_q, _ = _random_batch(seed, batch, n_actions)
    y = td_target(reward, done, next_q, gamma)
    for i in range(batch):
        best = max(next_q[i].tolist())
        expected = reward[i].item()
        if done[i].item() == 0.0:
            expected += gamma * best
        assert y[i].item() == pytest.approx(expected, rel=1e-5, abs=1e-5)


def test_eq_td_target_truncation_keeps_bootstrap():
    # A time-limit truncation is not a terminal state: the agent passes
    # done = terminated = 0 and the target keeps gamma * max Q(s', .).
    reward = torch.tensor([1.0, 1.0])
    next_q = torch.tensor([[2.0, 4.0], [2.0, 4.0]])
    terminated = torch.tensor([False, True])
    truncated = torch.tensor([True, False])
    y = td_target(reward, terminated, next_q, 0.5)
    assert y[0].item() == pytest.approx(1.0 + 0.5 * 4.0)  # truncated
    assert y[1].item() == pytest.approx(1.0)  # terminated
    # Marking the truncation as done would wrongly drop the bootstrap.
    wrong = td_target(reward, terminated | truncated, next_q, 0.5)
    assert wrong[0].item() != y[0].item()


def test_eq_td_target_bool_done_equals_float_done():
    _, reward, done, next_q, _ = _random_batch(0, 8, 3)
    torch.testing.assert_close(
        td_target(reward, done.bool(), next_q, 0.99),
        td_target(reward, done, next_q, 0.99),
    )


def test_eq_td_target_per_sample_gamma():
    reward = torch.tensor([0.0, 0.0, 1.0])
    done = torch.zeros(3)
    next_q = torch.tensor([[1.0], [1.0], [2.0]])
    gamma = torch.tensor([0.5, 0.25, 0.0])
    y = td_target(reward, done, next_q, gamma)
    torch.testing.assert_close(y, torch.tensor([0.5, 0.25, 1.0]))


@pytest.mark.parametrize("gamma", [-0.1, 1.5, float("nan"), "0.9"])
def test_eq_td_target_rejects_bad_gamma(gamma):
    with pytest.raises(RLTeachError, match="gamma"):
        td_target(torch.zeros(2), torch.zeros(2), torch.zeros(2, 3), gamma)


def test_eq_td_target_rejects_bad_shapes():
    with pytest.raises(RLTeachError, match="reward"):
        td_target(torch.zeros(2, 1), torch.zeros(2), torch.zeros(2, 3), 0.9)
    with pytest.raises(RLTeachError, match="next_q"):
        td_target(torch.zeros(2), torch.zeros(2), torch.zeros(2), 0.9)
    with pytest.raises(RLTeachError, match="gamma"):
        td_target(
            torch.zeros(2), torch.zeros(2), torch.zeros(2, 3), torch.ones(3)
        )


# --------------------------------------------------------- double_q_target


def test_eq_double_q_target_selects_online_evaluates_target():
    reward = torch.tensor([1.0])
    done = torch.tensor([0.0])
    online = torch.tensor([[1.0, 2.0]])  # online prefers action 1
    target = torch.tensor([[5.0, 0.5]])  # target prefers action 0
    y = double_q_target(reward, done, online, target, 0.5)
    assert y.item() == pytest.approx(1.0 + 0.5 * 0.5)
    # Plain DQN with the target network would take 5.0 instead.
    assert td_target(reward, done, target, 0.5).item() == pytest.approx(3.5)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 16),
    n_actions=st.integers(1, 6),
)
def test_eq_double_q_target_matches_naive_loop(seed, batch, n_actions):
    _, reward, done, online, target = _random_batch(seed, batch, n_actions)
    y = double_q_target(reward, done, online, target, 0.97)
    for i in range(batch):
        row = online[i].tolist()
        best = row.index(max(row))
        expected = reward[i].item()
        if done[i].item() == 0.0:
            expected += 0.97 * target[i, best].item()
        assert y[i].item() == pytest.approx(expected, rel=1e-5, abs=1e-5)


def test_eq_double_q_target_terminal_ignores_next_values():
    y = double_q_target(
        torch.tensor([3.0]),
        torch.tensor([1.0]),
        torch.tensor([[100.0, -100.0]]),
        torch.tensor([[50.0, 7.0]]),
        0.99,
    )
    assert y.item() == 3.0


def test_eq_double_q_target_rejects_mismatched_shapes():
    with pytest.raises(RLTeachError, match="next_q_target"):
        double_q_target(
            torch.zeros(2),
            torch.zeros(2),
            torch.zeros(2, 3),
            torch.zeros(2, 4),
            0.9,
        )


# ------------------------------------------------------------ nstep_return


def test_eq_nstep_return_hand_cases():
    rewards = torch.tensor([[1.0, 2.0, 4.0]] * 5)
    dones = torch.tensor(
        [
            [0.0, 0.0, 0.0],  # no termination: bootstrap with gamma^3
            [0.0, 0.0, 1.0],  # terminates on the last step
            [0.0, 1.0, 0.0],  # terminates in the middle
            [1.0, 0.0, 0.0],  # terminates at once
            [0.0, 1.0, 1.0],  # later flags belong to another episode
        ]
    )
    returns, discounts = nstep_return(rewards, dones, 0.5)
    torch.testing.assert_close(
        returns, torch.tensor([3.0, 3.0, 2.0, 1.0, 2.0])
    )
    torch.testing.assert_close(
        discounts, torch.tensor([0.125, 0.0, 0.0, 0.0, 0.0])
    )


def _naive_nstep(rewards, dones, gamma):
    returns, discounts = [], []
    for r_row, d_row in zip(rewards.tolist(), dones.tolist(), strict=True):
        total, terminated = 0.0, False
        for k, (r, d) in enumerate(zip(r_row, d_row, strict=True)):
            total += gamma**k * r
            if d:
                terminated = True
                break
        returns.append(total)
        discounts.append(0.0 if terminated else gamma ** len(r_row))
    return returns, discounts


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 12),
    n=st.integers(1, 6),
    gamma=st.floats(0.0, 1.0),
)
def test_eq_nstep_return_matches_naive_loop(seed, batch, n, gamma):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(batch, n, generator=g)
    dones = torch.rand(batch, n, generator=g) < 0.25
    returns, discounts = nstep_return(rewards, dones, gamma)
    exp_returns, exp_discounts = _naive_nstep(rewards, dones, gamma)
    torch.testing.assert_close(returns, torch.tensor(exp_returns))
    torch.testing.assert_close(discounts, torch.tensor(exp_discounts))


def test_eq_nstep_return_one_step_is_reward_and_gamma():
    rewards = torch.tensor([[2.0], [3.0]])
    dones = torch.tensor([[0.0], [1.0]])
    returns, discounts = nstep_return(rewards, dones, 0.9)
    torch.testing.assert_close(returns, torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(discounts, torch.tensor([0.9, 0.0]))


def test_eq_nstep_return_composes_with_td_target():
    rewards = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    dones = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    returns, discounts = nstep_return(rewards, dones, 0.5)
    next_q = torch.tensor([[8.0], [8.0]])
    y = td_target(returns, (discounts == 0).float(), next_q, discounts)
    torch.testing.assert_close(y, torch.tensor([1.75 + 1.0, 1.5]))


def test_eq_nstep_return_rejects_bad_input():
    with pytest.raises(RLTeachError, match="gamma"):
        nstep_return(torch.zeros(2, 3), torch.zeros(2, 3), 1.01)
    with pytest.raises(RLTeachError, match="dones"):
        nstep_return(torch.zeros(2, 3), torch.zeros(2, 2), 0.9)
    with pytest.raises(RLTeachError, match="rewards"):
        nstep_return(torch.zeros(2), torch.zeros(2), 0.9)


# ------------------------------------------------- soft / DDPG / TD3 targets


def test_eq_soft_q_target_hand_case():
    y = soft_q_target(
        reward=torch.tensor([1.0, 1.0]),
        done=torch.tensor([0.0, 1.0]),
        next_q1=torch.tensor([3.0, 3.0]),
        next_q2=torch.tensor([2.0, 9.0]),
        next_log_pi=torch.tensor([-1.0, -1.0]),
        alpha=0.5,
        gamma=0.9,
    )
    # min(3, 2) - 0.5 * (-1) = 2.5; 1 + 0.9 * 2.5 = 3.25
    torch.testing.assert_close(y, torch.tensor([3.25, 1.0]))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 16))
def test_eq_soft_q_target_matches_naive_loop(seed, batch):
    g, reward, done, q, _ = _random_batch(seed, batch, 2)
    log_pi = torch.randn(batch, generator=g)
    alpha = torch.tensor(0.3)
    y = soft_q_target(reward, done, q[:, 0], q[:, 1], log_pi, alpha, 0.99)
    for i in range(batch):
        soft_v = min(q[i, 0].item(), q[i, 1].item()) - 0.3 * log_pi[i].item()
        expected = reward[i].item() + 0.99 * (1 - done[i].item()) * soft_v
        assert y[i].item() == pytest.approx(expected, rel=1e-5, abs=1e-5)


def test_eq_soft_q_target_zero_alpha_is_td3_target():
    _, reward, done, q, _ = _random_batch(3, 10, 2)
    log_pi = torch.randn(10)
    torch.testing.assert_close(
        soft_q_target(reward, done, q[:, 0], q[:, 1], log_pi, 0.0, 0.99),
        td3_target(reward, done, q[:, 0], q[:, 1], 0.99),
    )


def test_eq_soft_q_target_rejects_negative_alpha():
    z = torch.zeros(2)
    with pytest.raises(RLTeachError, match="alpha"):
        soft_q_target(z, z, z, z, z, -0.1, 0.99)


def test_eq_ddpg_target_hand_case():
    y = ddpg_target(
        torch.tensor([1.0, -2.0]),
        torch.tensor([0.0, 1.0]),
        torch.tensor([10.0, 10.0]),
        0.99,
    )
    torch.testing.assert_close(y, torch.tensor([10.9, -2.0]))


def test_eq_ddpg_target_rejects_q_with_action_axis():
    with pytest.raises(RLTeachError, match="next_q"):
        ddpg_target(torch.zeros(4), torch.zeros(4), torch.zeros(4, 1), 0.99)


def test_eq_td3_target_uses_min_of_critics():
    y = td3_target(
        torch.tensor([0.0, 0.0]),
        torch.tensor([0.0, 0.0]),
        torch.tensor([1.0, 5.0]),
        torch.tensor([4.0, 2.0]),
        0.5,
    )
    torch.testing.assert_close(y, torch.tensor([0.5, 1.0]))


def test_eq_td3_smoothing_noise_is_clipped():
    g = torch.Generator().manual_seed(0)
    action = torch.zeros(2000, 3)
    out = smoothed_target_action(action, 10.0, 0.2, generator=g)
    assert out.abs().max().item() <= 0.2 + 1e-7
    # With sigma >> c nearly all noise is clipped to exactly +-c.
    at_bound = torch.isclose(out.abs(), torch.tensor(0.2))
    assert at_bound.float().mean().item() > 0.9


def test_eq_td3_smoothing_action_stays_in_range():
    g = torch.Generator().manual_seed(1)
    action = torch.tensor([[1.0, -1.0, 0.95]]).repeat(500, 1)
    out = smoothed_target_action(action, 0.2, 0.5, generator=g)
    assert out.max().item() <= 1.0 and out.min().item() >= -1.0
    assert (out[:, 0] < 1.0).any() and (out[:, 1] > -1.0).any()


def test_eq_td3_smoothing_noise_statistics_and_reproducibility():
    action = torch.full((20000, 1), 0.1)
    a = smoothed_target_action(
        action, 0.05, 0.5, generator=torch.Generator().manual_seed(7)
    )
    b = smoothed_target_action(
        action, 0.05, 0.5, generator=torch.Generator().manual_seed(7)
    )
    torch.testing.assert_close(a, b)
    noise = a - action
    assert abs(noise.mean().item()) < 0.002
    assert noise.std().item() == pytest.approx(0.05, rel=0.03)
    zero = smoothed_target_action(action, 0.0, 0.5)
    torch.testing.assert_close(zero, action)


def test_eq_td3_smoothing_rejects_negative_noise():
    with pytest.raises(RLTeachError, match="noise_std"):
        smoothed_target_action(torch.zeros(1, 1), -0.2, 0.5)
    with pytest.raises(RLTeachError, match="noise_clip"):
        smoothed_target_action(torch.zeros(1, 1), 0.2, -0.5)


# ------------------------------------------------------------------ polyak


def _net(seed):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 2))
    net.train()
    net(torch.randn(8, 3))  # move the batch-norm statistics and counter
    return net


def _tensors(net):
    return {**dict(net.named_parameters()), **dict(net.named_buffers())}


def test_eq_polyak_tau_one_equals_hard_update():
    online = _net(0)
    soft, hard = _net(1), _net(1)
    soft_update(soft, online, 1.0)
    hard_update(hard, online)
    for name, tensor in _tensors(online).items():
        assert torch.equal(_tensors(soft)[name], tensor), name
        assert torch.equal(_tensors(hard)[name], tensor), name


def test_eq_polyak_interpolation_is_exact():
    online, target = _net(0), _net(1)
    before = {k: v.detach().clone() for k, v in _tensors(target).items()}
    online_before = {
        k: v.detach().clone() for k, v in _tensors(online).items()
    }
    soft_update(target, online, 0.3)
    after = _tensors(target)
    for name, o in _tensors(online).items():
        assert torch.equal(o, online_before[name]), "online was modified"
        if o.is_floating_point():
            expected = 0.7 * before[name] + 0.3 * o.detach()
            torch.testing.assert_close(after[name], expected)
        else:  # integer buffer (num_batches_tracked) is copied
            assert torch.equal(after[name], o)


def test_eq_polyak_updates_buffers():
    online, target = _net(0), _net(1)
    online[1].running_mean.fill_(2.0)
    target[1].running_mean.fill_(0.0)
    soft_update(target, online, 0.25)
    torch.testing.assert_close(target[1].running_mean, torch.full((4,), 0.5))


def test_eq_polyak_repeated_updates_converge_geometrically():
    online, target = nn.Linear(2, 1), nn.Linear(2, 1)
    start = target.weight.detach().clone()
    for _ in range(10):
        soft_update(target, online, 0.1)
    expected = online.weight + 0.9**10 * (start - online.weight)
    torch.testing.assert_close(target.weight, expected.detach())


def test_eq_polyak_keeps_target_out_of_autograd():
    online = nn.Linear(2, 2)
    target = copy.deepcopy(online)
    with torch.no_grad():
        for p in online.parameters():
            p.add_(1.0)
    soft_update(target, online, 0.5)
    assert all(p.grad_fn is None for p in target.parameters())
    assert all(p.requires_grad for p in target.parameters())


@pytest.mark.parametrize("tau", [0.0, -0.1, 1.5, float("nan")])
def test_eq_polyak_rejects_bad_tau(tau):
    with pytest.raises(RLTeachError, match="tau"):
        soft_update(nn.Linear(2, 2), nn.Linear(2, 2), tau)


def test_eq_polyak_target_pair_equals_soft_update():
    online = _net(0)
    by_name, paired = _net(1), _net(1)
    pair = TargetPair(paired, online)
    for tau in (0.3, 0.05, 1.0, 0.5):
        soft_update(by_name, online, tau)
        pair.soft_update(tau)
        for name, tensor in _tensors(by_name).items():
            assert torch.equal(_tensors(paired)[name], tensor), (tau, name)
        with torch.no_grad():
            online[0].weight.add_(1.0)  # the online net keeps learning
    # loading a checkpoint copies into the same tensors: the pair still
    # averages the live target
    paired.load_state_dict(_net(2).state_dict())
    pair.soft_update(1.0)
    for name, tensor in _tensors(online).items():
        assert torch.equal(_tensors(paired)[name], tensor), name
    with pytest.raises(RLTeachError, match="tau"):
        pair.soft_update(0.0)
    with pytest.raises(RLTeachError, match="shape"):
        TargetPair(nn.Linear(2, 3), nn.Linear(2, 2))


def test_eq_polyak_rejects_mismatched_networks():
    with pytest.raises(RLTeachError, match="shape"):
        soft_update(nn.Linear(2, 3), nn.Linear(2, 2), 0.5)
    with pytest.raises(RLTeachError, match="different"):
        hard_update(nn.Linear(2, 2), nn.Linear(2, 2, bias=False))
