"""Derivation tests for tabular soft policy evaluation and iteration."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlteach.errors import RLTeachError
from rlteach.soft import (
    chain_mdp,
    gridworld_mdp,
    policy_iteration,
    soft_bellman_backup,
    soft_policy,
    soft_policy_evaluation,
    soft_policy_improvement,
    soft_policy_iteration,
    soft_state_value,
    soft_value,
)

TOL = 1e-10


def random_mdp(rng, n_states=4, n_actions=3, gamma=0.8):
    P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    R = rng.normal(size=(n_states, n_actions))
    return P, R, gamma


def random_policy(rng, n_states, n_actions):
    return rng.dirichlet(np.ones(n_actions), size=n_states)


# -- shipped MDPs ---------------------------------------------------------


@pytest.mark.parametrize("mdp", [chain_mdp(), gridworld_mdp()])
def test_shipped_mdps_are_valid(mdp):
    P, R, gamma = mdp
    assert P.shape == (R.shape[0], R.shape[1], R.shape[0])
    assert np.all(P >= 0)
    np.testing.assert_allclose(P.sum(axis=2), 1.0)
    assert 0 <= gamma < 1


def test_chain_mdp_hand_transitions():
    P, R, _ = chain_mdp(n_states=3, slip=0.25)
    # right from the middle: move with 0.75, stay with 0.25
    np.testing.assert_allclose(P[1, 1], [0.0, 0.25, 0.75])
    # left from state 0 hits the wall and stays
    np.testing.assert_allclose(P[0, 0], [1.0, 0.0, 0.0])
    assert R[0, 0] == 0.2 and R[2, 1] == 1.0 and R.sum() == 1.2


def test_chain_optimal_policy_walks_right():
    P, R, gamma = chain_mdp()
    pi, _, _ = policy_iteration(P, R, gamma, TOL)
    assert np.all(pi.argmax(axis=1) == 1)


def test_bad_inputs_raise():
    P, R, gamma = chain_mdp()
    with pytest.raises(RLTeachError, match="alpha"):
        soft_policy_iteration(P, R, gamma, 0.0, TOL)
    with pytest.raises(RLTeachError, match="gamma"):
        soft_policy_iteration(P, R, 1.0, 0.1, TOL)
    with pytest.raises(RLTeachError, match="P"):
        soft_policy_iteration(P * 2, R, gamma, 0.1, TOL)
    with pytest.raises(RLTeachError, match="pi"):
        soft_policy_evaluation(P, R, gamma, np.ones_like(R), 0.1, TOL)
    with pytest.raises(RLTeachError, match="slip"):
        chain_mdp(slip=1.0)


# -- soft value -----------------------------------------------------------


def test_eq_soft_value_hand_case():
    q = np.array([[1.0, 2.0], [0.0, 0.0]])
    alpha = 0.5
    expected = alpha * np.log(np.exp(q / alpha).sum(axis=1))
    np.testing.assert_allclose(soft_value(q, alpha), expected)
    np.testing.assert_allclose(soft_value(q, 1.0)[1], np.log(2.0))


def test_eq_soft_value_stable_for_large_values():
    q = np.array([1000.0, 999.0])
    v = soft_value(q, 0.01)
    assert np.isfinite(v)
    np.testing.assert_allclose(v, 1000.0 + 0.01 * np.log1p(np.exp(-100)))


@settings(max_examples=50, deadline=None)
@given(
    st.integers(1, 5),
    st.integers(1, 6),
    st.floats(1e-3, 10.0),
    st.integers(0, 2**31 - 1),
)
def test_eq_soft_value_bounds_and_policy_identity(S, A, alpha, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(scale=3.0, size=(S, A))
    v = soft_value(q, alpha)
    # max_a Q <= V <= max_a Q + alpha log A
    assert np.all(v >= q.max(axis=1) - 1e-12)
    assert np.all(v <= q.max(axis=1) + alpha * np.log(A) + 1e-9)
    # V is the soft state value of the Boltzmann policy
    pi = soft_policy(q, alpha)
    np.testing.assert_allclose(pi.sum(axis=1), 1.0)
    np.testing.assert_allclose(
        soft_state_value(q, pi, alpha), v, rtol=1e-9, atol=1e-9
    )
    # and pi = exp((Q - V) / alpha)
    np.testing.assert_allclose(
        pi, np.exp((q - v[:, None]) / alpha), rtol=1e-9, atol=1e-12
    )


def test_eq_soft_value_state_value_naive_loop():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 4))
    pi = random_policy(rng, 3, 4)
    pi[0] = [0.0, 1.0, 0.0, 0.0]  # 0 log 0 = 0
    alpha = 0.3
    naive = np.zeros(3)
    for s in range(3):
        for a in range(4):
            if pi[s, a] > 0:
                naive[s] += pi[s, a] * (q[s, a] - alpha * np.log(pi[s, a]))
    np.testing.assert_allclose(soft_state_value(q, pi, alpha), naive)


# -- soft Bellman equation ------------------------------------------------


def test_eq_soft_bellman_backup_naive_loop():
    rng = np.random.default_rng(1)
    P, R, gamma = random_mdp(rng)
    pi = random_policy(rng, 4, 3)
    q = rng.normal(size=(4, 3))
    alpha = 0.7
    naive = np.zeros_like(q)
    for s in range(4):
        for a in range(3):
            total = R[s, a]
            for s2 in range(4):
                v = sum(
                    pi[s2, a2] * (q[s2, a2] - alpha * np.log(pi[s2, a2]))
                    for a2 in range(3)
                )
                total += gamma * P[s, a, s2] * v
            naive[s, a] = total
    np.testing.assert_allclose(
        soft_bellman_backup(P, R, gamma, pi, alpha, q), naive
    )


@pytest.mark.parametrize("alpha", [0.0, 0.05, 0.5, 2.0])
def test_eq_soft_bellman_fixed_point(alpha):
    rng = np.random.default_rng(2)
    P, R, gamma = random_mdp(rng, n_states=5, n_actions=3, gamma=0.9)
    pi = random_policy(rng, 5, 3)
    q = soft_policy_evaluation(P, R, gamma, pi, alpha, TOL)
    np.testing.assert_allclose(
        soft_bellman_backup(P, R, gamma, pi, alpha, q), q, atol=1e-9
    )
    # equals the linear-system solution
    # Q = R + gamma P (Pi Q + alpha H)  <=>  (I - gamma P Pi) Q = R + ...
    S, A = R.shape
    Pi = np.zeros((S, S * A))
    for s in range(S):
        Pi[s, s * A : (s + 1) * A] = pi[s]
    Pflat = P.reshape(S * A, S)
    entropy = -(pi * np.log(pi)).sum(axis=1)
    rhs = R.reshape(-1) + gamma * Pflat @ (alpha * entropy)
    exact = np.linalg.solve(np.eye(S * A) - gamma * Pflat @ Pi, rhs)
    np.testing.assert_allclose(q.reshape(-1), exact, atol=1e-9)


def test_eq_soft_bellman_tolerance_is_sup_norm_error():
    P, R, gamma = chain_mdp(gamma=0.95)
    pi = np.full(R.shape, 0.5)
    exact = soft_policy_evaluation(P, R, gamma, pi, 0.1, 1e-12)
    for tol in (1e-1, 1e-3, 1e-6):
        approx = soft_policy_evaluation(P, R, gamma, pi, 0.1, tol)
        assert np.abs(approx - exact).max() <= tol


def test_eq_soft_bellman_one_state_hand_case():
    # one state, two actions, uniform policy: every step earns the mean
    # reward plus alpha * log 2 of entropy, forever.
    P = np.ones((1, 2, 1))
    R = np.array([[1.0, 3.0]])
    gamma, alpha = 0.5, 0.4
    pi = np.array([[0.5, 0.5]])
    q = soft_policy_evaluation(P, R, gamma, pi, alpha, TOL)
    v = (2.0 + alpha * np.log(2.0)) / (1 - gamma)
    np.testing.assert_allclose(q, R + gamma * v, atol=1e-9)


# -- soft policy improvement and iteration --------------------------------


def test_eq_soft_policy_improvement_one_state_hand_case():
    # soft optimum: V* = alpha logsumexp(r / alpha) / (1 - gamma) and
    # pi* = softmax(r / alpha)
    P = np.ones((1, 2, 1))
    R = np.array([[1.0, 3.0]])
    gamma, alpha = 0.5, 0.4
    pi, q, _ = soft_policy_iteration(P, R, gamma, alpha, TOL)
    z = np.exp(R[0] / alpha)
    np.testing.assert_allclose(pi[0], z / z.sum(), atol=1e-9)
    v_star = alpha * np.log(z.sum()) / (1 - gamma)
    np.testing.assert_allclose(q[0], R[0] + gamma * v_star, atol=1e-8)
    np.testing.assert_allclose(soft_value(q, alpha), [v_star], atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("alpha", [0.05, 0.5, 3.0])
def test_eq_soft_policy_improvement_never_lowers_soft_value(seed, alpha):
    rng = np.random.default_rng(seed)
    P, R, gamma = random_mdp(rng, n_states=5, n_actions=3, gamma=0.9)
    pi = random_policy(rng, 5, 3)
    for _ in range(4):
        q = soft_policy_evaluation(P, R, gamma, pi, alpha, TOL)
        pi_new = soft_policy_improvement(q, alpha)
        q_new = soft_policy_evaluation(P, R, gamma, pi_new, alpha, TOL)
        assert np.all(q_new >= q - 1e-8)
        v = soft_state_value(q, pi, alpha)
        v_new = soft_state_value(q_new, pi_new, alpha)
        assert np.all(v_new >= v - 1e-8)
        pi = pi_new


def test_eq_soft_policy_improvement_history_is_monotone():
    P, R, gamma = gridworld_mdp()
    alpha = 0.1
    pi, q, history = soft_policy_iteration(P, R, gamma, alpha, TOL)
    assert len(history) >= 3
    for (_, q_old), (_, q_new) in zip(history, history[1:], strict=False):
        assert np.all(q_new >= q_old - 1e-8)
    # at convergence Q is the soft-optimal fixed point:
    # Q = R + gamma P V with V = alpha logsumexp(Q / alpha)
    np.testing.assert_allclose(
        q, R + gamma * P @ soft_value(q, alpha), atol=1e-8
    )
    np.testing.assert_allclose(pi, soft_policy(q, alpha), atol=1e-12)


def test_eq_soft_policy_improvement_beats_random_policies():
    rng = np.random.default_rng(3)
    P, R, gamma = random_mdp(rng, n_states=4, n_actions=3, gamma=0.8)
    alpha = 0.5
    pi_star, q_star, _ = soft_policy_iteration(P, R, gamma, alpha, TOL)
    v_star = soft_state_value(q_star, pi_star, alpha)
    for _ in range(20):
        pi = random_policy(rng, 4, 3)
        q = soft_policy_evaluation(P, R, gamma, pi, alpha, TOL)
        assert np.all(soft_state_value(q, pi, alpha) <= v_star + 1e-8)


@pytest.mark.parametrize("mdp", [chain_mdp(), gridworld_mdp()])
def test_eq_soft_policy_improvement_alpha_to_zero_limit(mdp):
    P, R, gamma = mdp
    pi0, q0, _ = policy_iteration(P, R, gamma, TOL)
    n_actions = R.shape[1]
    errors = []
    for alpha in (1.0, 0.1, 0.01, 0.001):
        pi, q, _ = soft_policy_iteration(P, R, gamma, alpha, TOL)
        gap = q - q0
        # entropy can only add value, at most alpha log|A| per step
        assert np.all(gap >= -1e-8)
        assert np.all(gap <= alpha * np.log(n_actions) / (1 - gamma) + 1e-8)
        errors.append(np.abs(gap).max())
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 1e-2
    # the soft policy concentrates on the greedy actions (a gridworld has
    # ties: right and down can be equally good)
    optimal = q0 >= q0.max(axis=1, keepdims=True) - 1e-9
    assert np.all((pi * optimal).sum(axis=1) > 0.99)
    assert np.all(pi0[~optimal] == 0)


def test_policy_iteration_matches_value_iteration():
    rng = np.random.default_rng(4)
    P, R, gamma = random_mdp(rng, n_states=6, n_actions=3, gamma=0.9)
    _, q, _ = policy_iteration(P, R, gamma, TOL)
    q_vi = np.zeros_like(R)
    for _ in range(2000):
        q_vi = R + gamma * P @ q_vi.max(axis=1)
    np.testing.assert_allclose(q, q_vi, atol=1e-8)
