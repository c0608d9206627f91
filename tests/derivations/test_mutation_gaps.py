"""Tests that close the gaps mutation testing found: each fails for a
plausible wrong version of code whose other tests still pass."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rlteach import losses, soft
from rlteach.errors import RLTeachError
from rlteach.nets.critics import TwinQ
from rlteach.nets.gaussian import SquashedGaussianPolicy
from rlteach.nets.noisy import NoisyLinear
from rlteach.replay import PrioritizedReplay, SumTree, UniformReplay

# -- sum tree ---------------------------------------------------------------


def assert_prefix_sums_skip_zero_leaves(leaves, top):
    """Every u equal to a prefix sum of ``leaves`` (and 0) is found at the
    first leaf whose running sum exceeds it, which has positive mass."""
    tree = SumTree(len(leaves), fanout=2, top=top)
    tree.update(np.arange(len(leaves)), leaves)
    cum = np.cumsum(leaves)
    u = np.unique(np.concatenate([[0.0], cum[cum < cum[-1]]]))
    found = tree.find(u)
    np.testing.assert_array_equal(found, np.searchsorted(cum, u, "right"))
    assert np.all(np.asarray(leaves)[found] > 0)


@pytest.mark.parametrize(
    "leaves",
    [
        [0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0],
        [1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 2.0],
        [0.0, 0.0, 0.0, 0.5, 0.0, 0.5, 0.0, 0.0],
    ],
)
def test_descent_on_an_exact_prefix_sum_skips_zero_leaves(leaves):
    """u equal to a prefix sum belongs to the next leaf of positive mass
    (strict ``cum > u``): never to a zero-priority leaf before it."""
    assert_prefix_sums_skip_zero_leaves(leaves, top=1)


@pytest.mark.parametrize("top", [2, 4])
def test_exact_prefix_sums_of_the_top_level_skip_zero_nodes(top):
    """The top level is searched with ``searchsorted(side="right")``: a u
    on the boundary of a top node whose whole subtree has zero mass goes
    past it, as in the levels below."""
    # fanout 2, 8 leaves: top nodes of 4, 2 leaves; some subtrees all zero
    leaves = [0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 3.0]
    assert_prefix_sums_skip_zero_leaves(leaves, top=top)


def test_an_update_of_more_than_one_chunk_refreshes_every_ancestor():
    n = 10_000  # more than the 4,096 leaves one refresh pass takes
    tree = SumTree(n, fanout=4, top=1)
    rng = np.random.default_rng(0)
    p = rng.uniform(0.5, 1.5, n)
    tree.update(np.arange(n), p)
    assert tree.total == pytest.approx(p.sum(), rel=1e-12)
    assert tree.min == p.min()
    # every leaf, the last chunk's included, is found at its own interval
    u = np.cumsum(p) - p / 2
    np.testing.assert_array_equal(tree.find(u), np.arange(n))


def test_an_infinite_priority_among_finite_ones_is_refused():
    tree = SumTree(4)
    with pytest.raises(RLTeachError, match="finite"):
        tree.update([0, 1], [1.0, math.inf])
    with pytest.raises(RLTeachError, match="finite"):
        tree.update([0, 1, 2], [math.inf, 1.0, 2.0])


# -- prioritized replay -----------------------------------------------------


def per(n_step=3, omega=1.0):
    storage = UniformReplay(
        16, (2,), np.float32, (), np.int64, n_step=n_step, seed=0
    )
    return PrioritizedReplay(
        storage, omega=omega, beta_start=0.4, beta_end=1.0, beta_steps=10
    )


def add(buf, t):
    buf.add([t, t], 0, 1.0, [t + 1, t + 1], False, False)


def test_a_learned_priority_below_one_survives_a_later_add():
    buf = per()
    add(buf, 0)
    buf.add([1, 1], 0, 1.0, [2, 2], True, False)  # the episode ends
    buf.update_priorities([0, 1], [0.3, 0.2])
    learned = buf.tree[[0, 1]]
    assert np.all(learned < 1.0)
    add(buf, 2)  # a new episode; the add re-checks slots 0 and 1
    assert {0, 1} <= set(buf.storage.last_touched.tolist())
    np.testing.assert_array_equal(buf.tree[[0, 1]], learned)


def test_td_errors_that_require_grad_are_accepted():
    buf = per()
    for t in range(5):
        add(buf, t)
    err = torch.tensor([0.25, 0.5], requires_grad=True) * 2
    buf.update_priorities([0, 1], err)
    np.testing.assert_allclose(
        buf.tree[[0, 1]], [0.5 + 1e-6, 1.0 + 1e-6], rtol=1e-12
    )


def test_eps_is_exactly_one_millionth():
    buf = per(omega=1.0)
    for t in range(5):
        add(buf, t)
    buf.update_priorities([0], [0.0])
    assert buf.eps == 1e-6
    assert buf.tree[[0]][0] == pytest.approx(1e-6, rel=1e-12)


# -- squashed Gaussian policy -----------------------------------------------


def test_sample_action_is_tanh_of_mu_plus_sigma_epsilon():
    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(3, 2, (16,))
    obs = torch.randn(5, 3)
    torch.manual_seed(1)
    action = policy.sample_action(obs)
    torch.manual_seed(1)
    mu, log_std = policy.distribution_params(obs)
    eps = torch.randn_like(mu)
    torch.testing.assert_close(action, torch.tanh(mu + log_std.exp() * eps))
    torch.testing.assert_close(
        policy.sample_action(obs, deterministic=True), torch.tanh(mu)
    )
    assert not torch.equal(policy.sample_action(obs), action)  # random


# -- tabular soft RL --------------------------------------------------------


def test_chain_mdp_every_row():
    P, R, gamma = soft.chain_mdp(4, slip=0.1, gamma=0.8, left_reward=0.2)
    expected = np.zeros((4, 2, 4))
    for s in range(4):
        left, right = max(s - 1, 0), min(s + 1, 3)
        expected[s, 0, left] += 0.9
        expected[s, 1, right] += 0.9
        expected[s, :, s] += 0.1
    np.testing.assert_allclose(P, expected)
    reward = np.zeros((4, 2))
    reward[0, 0], reward[3, 1] = 0.2, 1.0
    np.testing.assert_array_equal(R, reward)
    assert gamma == 0.8


def test_gridworld_mdp_walls_moves_and_goal():
    P, R, _ = soft.gridworld_mdp(2, 3, slip=0.1, step_reward=-0.5)
    # states 0 1 2 / 3 4 5; actions up, right, down, left; goal 5
    moves = {
        (0, 0): 0, (0, 1): 1, (0, 2): 3, (0, 3): 0,
        (1, 0): 1, (1, 1): 2, (1, 2): 4, (1, 3): 0,
        (2, 0): 2, (2, 1): 2, (2, 2): 5, (2, 3): 1,
        (3, 0): 0, (3, 1): 4, (3, 2): 3, (3, 3): 3,
        (4, 0): 1, (4, 1): 5, (4, 2): 4, (4, 3): 3,
    }  # fmt: skip
    for (s, a), s2 in moves.items():
        expected = np.zeros(6)
        expected[s2] += 0.9
        expected[s] += 0.1
        np.testing.assert_allclose(P[s, a], expected, err_msg=f"{s},{a}")
        assert R[s, a] == -0.5
    np.testing.assert_array_equal(P[5, :, 0], 1.0)
    np.testing.assert_array_equal(R[5], 1.0)


def test_alpha_zero_is_ordinary_policy_evaluation():
    P, R, gamma = soft.chain_mdp(5, slip=0.2, gamma=0.9)
    pi = np.random.default_rng(0).dirichlet(np.ones(2), size=5)
    q = np.random.default_rng(1).normal(size=(5, 2))
    np.testing.assert_allclose(
        soft.soft_state_value(q, pi, 0.0), (pi * q).sum(-1)
    )
    # Q = R + gamma P V, V = sum_a pi Q: one linear solve
    S, A = R.shape
    M = np.einsum("sat,tb->satb", P, pi).reshape(S * A, S * A)
    exact = np.linalg.solve(np.eye(S * A) - gamma * M, R.reshape(-1))
    q_pi = soft.soft_policy_evaluation(P, R, gamma, pi, 0.0, tol=1e-10)
    np.testing.assert_allclose(q_pi, exact.reshape(S, A), atol=1e-8)


# -- losses -----------------------------------------------------------------


def test_categorical_kl_sends_no_gradient_to_the_target():
    logits = torch.randn(4, 5, requires_grad=True)
    target = torch.softmax(torch.randn(4, 5), -1).requires_grad_(True)
    losses.categorical_kl(logits, target).sum().backward()
    assert logits.grad is not None and target.grad is None


# -- pinned defaults --------------------------------------------------------


def test_sigma0_defaults_to_one_half():
    layer = NoisyLinear(9, 4)
    assert layer.sigma0 == 0.5
    torch.testing.assert_close(
        layer.weight_sigma, torch.full((4, 9), 0.5 / 3.0)
    )
    for net in (
        SquashedGaussianPolicy(3, 2, (8,), noisy=True),
        TwinQ(3, 2, (8,), noisy=True),
    ):
        sigmas = [
            m.sigma0 for m in net.modules() if isinstance(m, NoisyLinear)
        ]
        assert sigmas and set(sigmas) == {0.5}


# -- gaps found by the full mutation run (book/performance.md, "Quality") ---


def test_gridworld_moves_one_cell_in_a_grid_of_four_rows():
    """Away from the walls each action moves one cell (in fewer rows a
    move of two cells and one end on the same cell at the wall)."""
    P, _, _ = soft.gridworld_mdp(4, 3, slip=0.0)
    # states 0 1 2 / 3 4 5 / 6 7 8 / 9 10 11; actions up, right, down, left
    assert [int(P[7, a].argmax()) for a in range(4)] == [4, 8, 10, 6]
    assert [int(P[4, a].argmax()) for a in range(4)] == [1, 5, 7, 3]
    assert soft.gridworld_mdp()[0].shape == (12, 4, 12)  # 3 x 4 by default
    assert soft.chain_mdp()[0].shape == (5, 2, 5)  # 5 states by default


def test_policy_iteration_evaluates_with_alpha_zero_and_keeps_history():
    P, R, gamma = soft.chain_mdp(4, slip=0.1, gamma=0.8, left_reward=0.2)
    pi, q, history = soft.policy_iteration(P, R, gamma, 1e-10)
    # q is the hard fixed point: Q = R + gamma P max_a' Q
    backup = R + gamma * P @ q.max(axis=1)
    np.testing.assert_allclose(q, backup, atol=1e-8)
    assert history and all(len(h) == 2 for h in history)
    np.testing.assert_array_equal(history[-1][0], pi)


@pytest.mark.parametrize(
    "fn",
    [
        lambda q: soft.soft_value(q, 0.0),
        lambda q: soft.soft_policy(q, 0.0),
        lambda q: soft.soft_policy_iteration(*soft.chain_mdp(3), 0.0, 1e-6),
    ],
)
def test_soft_functions_refuse_alpha_zero(fn):
    with pytest.raises(RLTeachError, match="alpha"):
        fn(np.zeros((3, 2)))


def test_sum_tree_scalar_priority_scalar_read_and_small_totals():
    tree = SumTree(4)
    tree.update([0, 1], 0.25)  # one priority for several leaves
    np.testing.assert_array_equal(tree[[0, 1]], [0.25, 0.25])
    assert np.ndim(tree[1]) == 0 and tree[1] == 0.25
    # a total below 1 can be sampled
    assert set(tree.sample(8, np.random.default_rng(0)).tolist()) <= {0, 1}


def test_sum_tree_sample_draws_one_independent_u_per_segment():
    """u_b = (b + U_b) total / B with independent U_b: with 1,000 equal
    leaves and 10 segments, the leaf drawn in segment b is 100 b plus
    100 U_b, so the offsets inside the segments differ."""
    tree = SumTree(1000, fanout=4, top=1)
    tree.update(np.arange(1000), 1.0)
    got = tree.sample(10, np.random.default_rng(3))
    expected = np.floor((np.arange(10) + np.random.default_rng(3).random(10))
                        * 100).astype(np.int64)  # fmt: skip
    np.testing.assert_array_equal(got, expected)
    assert len(set((got % 100).tolist())) > 1


def test_sum_tree_state_without_a_fanout_is_a_binary_tree():
    binary = SumTree(8, fanout=2, top=1)
    binary.update(np.arange(8), np.arange(8.0))
    state = binary.state_dict()
    state.pop("fanout", None)  # written before the fan-out was configurable
    restored = SumTree(8, fanout=2, top=1)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored[np.arange(8)], np.arange(8.0))
    with pytest.raises(RLTeachError, match="fan-out"):
        SumTree(8, fanout=4, top=1).load_state_dict(state)


def test_prioritized_replay_over_a_filled_storage_and_its_ranges():
    storage = UniformReplay(16, (2,), np.float32, (), np.int64, seed=0)
    for t in range(5):
        storage.add([t, t], 0, 1.0, [t + 1, t + 1], False, False)
    buf = PrioritizedReplay(storage, 0.5, 0.4, 1.0, 10)
    valid = storage.valid_at(np.arange(16))
    assert valid.sum() >= 4
    np.testing.assert_array_equal(buf.tree[np.flatnonzero(valid)], 1.0)
    assert buf.tree.total == valid.sum()
    batch = buf.sample(4, step=0)
    assert batch.weights.dtype == torch.float32
    # the ends of each documented range are accepted
    PrioritizedReplay(UniformReplay(4, (2,), np.float32, (), np.int64),
                      0.0, 0.0, 1.0, 1)  # fmt: skip


def test_policy_shapes_bounds_and_given_noise():
    policy = SquashedGaussianPolicy(1, 3, (8,))  # obs_dim 1; Hopper's 3
    obs = torch.randn(4, 1)
    mu, log_std = policy.distribution_params(obs)
    assert mu.shape == log_std.shape == (4, 3)
    noise = torch.randn(4, 3)
    action, _ = policy(obs, noise=noise)
    torch.testing.assert_close(action, torch.tanh(mu + log_std.exp() * noise))
    with pytest.raises(RLTeachError, match="log_std_bounds|lo"):
        SquashedGaussianPolicy(2, 1, (8,), log_std_bounds=(1.0, 1.0))


def test_noisy_layers_take_the_given_sigma0_and_one_input():
    from rlteach.nets.noisy import linear_layer

    layer = linear_layer(True, 0.1)(3, 2)
    assert layer.sigma0 == 0.1
    NoisyLinear(1, 1)  # one input feature is a valid layer
    with pytest.raises(RLTeachError, match="sigma0"):
        NoisyLinear(2, 2, sigma0=-0.1)
    NoisyLinear(2, 2, sigma0=0.0)  # sigma0 = 0: a plain linear layer


def test_sac_actor_loss_accepts_alpha_zero():
    log_pi, q = torch.tensor([-1.0, 0.5]), torch.tensor([2.0, 3.0])
    loss = losses.sac_actor_loss(log_pi, q, q + 1, 0.0)
    assert loss.item() == pytest.approx(-2.5)


def test_a_support_that_is_not_one_dimensional_or_evenly_spaced_is_refused():
    from rlteach import distributional

    probs = torch.full((2, 3), 1 / 3)
    args = (torch.zeros(2), torch.zeros(2), 0.9)
    with pytest.raises(RLTeachError, match="support"):
        distributional.categorical_projection(
            probs, *args, torch.tensor([[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]])
        )
    # steps of 0.499 and 0.501 around 0.5 (0.2% off): not evenly spaced
    with pytest.raises(RLTeachError, match="evenly spaced"):
        distributional.categorical_projection(
            probs, *args, torch.tensor([0.0, 0.499, 1.0], dtype=torch.float64)
        )
