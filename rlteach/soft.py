r"""Tabular maximum-entropy RL: soft policy evaluation and iteration.

Soft Actor-Critic is soft policy iteration with function approximation.
On a finite MDP every step of soft policy iteration can be computed
exactly, so its claims (the soft Bellman operator has a unique fixed
point, soft policy improvement never lowers the soft value, the soft
optimum tends to the ordinary optimum as :math:`\alpha \to 0`) can be
checked numerically. This module does that with numpy arrays:

- ``P[s, a, s']`` transition probabilities, shape ``[S, A, S]``;
- ``R[s, a]`` expected reward, shape ``[S, A]``;
- ``pi[s, a]`` a stochastic policy, shape ``[S, A]``, rows sum to 1;
- ``q[s, a]`` a soft action value, shape ``[S, A]``.

Two small MDPs ship with the library: :func:`chain_mdp` (a slippery chain
with a small reward at one end and a large one at the other) and
:func:`gridworld_mdp` (a small grid with a goal).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rlteach.errors import RLTeachError, require

__all__ = [
    "FiniteMDP",
    "chain_mdp",
    "gridworld_mdp",
    "soft_value",
    "soft_policy",
    "soft_bellman_backup",
    "soft_state_value",
    "soft_policy_evaluation",
    "soft_policy_improvement",
    "soft_policy_iteration",
    "policy_iteration",
]

_MAX_SWEEPS = 1_000_000
_MAX_ITERATIONS = 10_000


class FiniteMDP(NamedTuple):
    r"""A finite discounted MDP; unpacks as ``P, R, gamma = mdp``.

    Attributes
    ----------
    P : np.ndarray
        ``[S, A, S]`` transition probabilities :math:`p(s' \mid s, a)`.
    R : np.ndarray
        ``[S, A]`` expected immediate reward :math:`r(s, a)`.
    gamma : float
        Discount factor :math:`\gamma \in [0, 1)`.
    """

    P: np.ndarray
    R: np.ndarray
    gamma: float


def chain_mdp(
    n_states: int = 5,
    slip: float = 0.1,
    gamma: float = 0.9,
    left_reward: float = 0.2,
    right_reward: float = 1.0,
) -> FiniteMDP:
    r"""A slippery chain of ``n_states`` states with two actions.

    Action 0 moves left, action 1 moves right; with probability ``slip``
    the agent stays where it is instead. Pushing left in state 0 pays
    ``left_reward``; pushing right in the last state pays
    ``right_reward``. Both ends are walls (the agent stays), so the task
    never ends. A myopic agent settles for the small reward near the start;
    a far-sighted one walks to the large reward.

    Parameters
    ----------
    n_states : int
        Number of states, at least 2.
    slip : float
        Probability in ``[0, 1)`` that a move fails.
    gamma : float
        Discount factor in ``[0, 1)``.
    left_reward, right_reward : float
        Rewards at the two ends.

    Returns
    -------
    FiniteMDP
        ``P [S, 2, S]``, ``R [S, 2]``, ``gamma``.
    """
    require(n_states >= 2, f"n_states={n_states}: a chain needs at least 2.")
    require(0.0 <= slip < 1.0, f"slip={slip}: use a value in [0, 1).")
    _check_gamma(gamma)
    P = np.zeros((n_states, 2, n_states))
    R = np.zeros((n_states, 2))
    for s in range(n_states):
        for a, step in enumerate((-1, 1)):
            s_next = min(max(s + step, 0), n_states - 1)
            P[s, a, s_next] += 1.0 - slip
            P[s, a, s] += slip
    R[0, 0] = left_reward
    R[n_states - 1, 1] = right_reward
    return FiniteMDP(P, R, gamma)


def gridworld_mdp(
    rows: int = 3,
    cols: int = 4,
    slip: float = 0.1,
    gamma: float = 0.9,
    goal_reward: float = 1.0,
    step_reward: float = 0.0,
) -> FiniteMDP:
    r"""A ``rows x cols`` grid; the goal is the bottom-right cell.

    States are numbered row-major, ``s = row * cols + col``, starting at
    the top-left. Actions are up, right, down, left (0..3); a move into a
    wall leaves the agent in place, and with probability ``slip`` the
    agent stays put instead of moving. Any action in the goal cell pays
    ``goal_reward`` and sends the agent back to the start (state 0), so
    the task is continuing and every state has a well-defined value.
    Every other step pays ``step_reward``.

    Parameters
    ----------
    rows, cols : int
        Grid size; at least two cells in all.
    slip : float
        Probability in ``[0, 1)`` that a move fails.
    gamma : float
        Discount factor in ``[0, 1)``.
    goal_reward, step_reward : float
        Rewards.

    Returns
    -------
    FiniteMDP
        ``P [S, 4, S]``, ``R [S, 4]``, ``gamma`` with ``S = rows * cols``.
    """
    require(
        rows >= 1 and cols >= 1 and rows * cols >= 2,
        f"rows={rows}, cols={cols}: the grid needs at least two cells.",
    )
    require(0.0 <= slip < 1.0, f"slip={slip}: use a value in [0, 1).")
    _check_gamma(gamma)
    n = rows * cols
    goal = n - 1
    moves = ((-1, 0), (0, 1), (1, 0), (0, -1))
    P = np.zeros((n, 4, n))
    R = np.full((n, 4), float(step_reward))
    for s in range(n):
        r, c = divmod(s, cols)
        for a, (dr, dc) in enumerate(moves):
            if s == goal:
                P[s, a, 0] = 1.0
                R[s, a] = goal_reward
                continue
            r2 = min(max(r + dr, 0), rows - 1)
            c2 = min(max(c + dc, 0), cols - 1)
            P[s, a, r2 * cols + c2] += 1.0 - slip
            P[s, a, s] += slip
    return FiniteMDP(P, R, gamma)


def soft_value(q: np.ndarray, alpha: float) -> np.ndarray:
    r"""Soft (log-sum-exp) value of the Boltzmann policy over ``q``.

    Math
    ----
    .. math::
        V(s) = \alpha \log \sum_a \exp\big(Q(s, a) / \alpha\big)

    ``q`` is :math:`Q` ``[..., A]``, ``alpha`` is :math:`\alpha > 0`. It
    is computed as :math:`m + \alpha \log \sum_a e^{(Q - m)/\alpha}` with
    :math:`m = \max_a Q`, which never overflows; as :math:`\alpha \to 0`
    it tends to :math:`\max_a Q`.

    Parameters
    ----------
    q : np.ndarray
        ``[..., A]`` action values.
    alpha : float
        Temperature, > 0.

    Returns
    -------
    np.ndarray
        ``[...]`` soft values.

    Book: eq-soft-value
    """
    _check_alpha(alpha, allow_zero=False)
    q = np.asarray(q, dtype=np.float64)
    m = q.max(axis=-1)
    z = np.exp((q - m[..., None]) / alpha).sum(axis=-1)
    return m + alpha * np.log(z)


def soft_policy(q: np.ndarray, alpha: float) -> np.ndarray:
    r"""Boltzmann policy :math:`\pi(a|s) \propto \exp(Q(s,a)/\alpha)`.

    Math
    ----
    .. math::
        \pi(a \mid s) = \exp\big((Q(s, a) - V(s)) / \alpha\big)

    with :math:`V` the :func:`soft_value` of ``q``; ``q`` is
    :math:`Q` ``[..., A]``, ``alpha`` is :math:`\alpha`. Computed as a
    softmax of :math:`Q / \alpha` after subtracting the row maximum.

    Parameters
    ----------
    q : np.ndarray
        ``[..., A]`` action values.
    alpha : float
        Temperature, > 0.

    Returns
    -------
    np.ndarray
        ``[..., A]`` probabilities summing to 1 over the last axis.

    Book: eq-soft-policy-improvement
    """
    _check_alpha(alpha, allow_zero=False)
    q = np.asarray(q, dtype=np.float64)
    e = np.exp((q - q.max(axis=-1, keepdims=True)) / alpha)
    return e / e.sum(axis=-1, keepdims=True)


def soft_state_value(
    q: np.ndarray, pi: np.ndarray, alpha: float
) -> np.ndarray:
    r"""Soft state value of policy ``pi``: expected Q plus entropy bonus.

    Math
    ----
    .. math::
        V^\pi(s) = \sum_a \pi(a \mid s)
            \big(Q(s, a) - \alpha \log \pi(a \mid s)\big)

    ``q`` is :math:`Q` ``[S, A]``, ``pi`` is :math:`\pi` ``[S, A]``,
    ``alpha`` is :math:`\alpha \ge 0`; :math:`0 \log 0 = 0`. For the
    Boltzmann policy of ``q`` this equals :func:`soft_value`.

    Parameters
    ----------
    q, pi : np.ndarray
        ``[S, A]`` action values and policy.
    alpha : float
        Temperature, >= 0 (0 gives the ordinary :math:`V^\pi`).

    Returns
    -------
    np.ndarray
        ``[S]`` soft state values.

    Book: eq-soft-value
    """
    _check_alpha(alpha, allow_zero=True)
    pi = np.asarray(pi, dtype=np.float64)
    safe = np.where(pi > 0.0, pi, 1.0)
    pi_log_pi = np.where(pi > 0.0, pi * np.log(safe), 0.0)
    return (pi * q).sum(axis=-1) - alpha * pi_log_pi.sum(axis=-1)


def soft_bellman_backup(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    pi: np.ndarray,
    alpha: float,
    q: np.ndarray,
) -> np.ndarray:
    r"""One application of the soft Bellman operator :math:`T^\pi`.

    Math
    ----
    .. math::
        (T^\pi Q)(s, a) = r(s, a) + \gamma \sum_{s'} p(s' \mid s, a)
            \sum_{a'} \pi(a' \mid s')
            \big(Q(s', a') - \alpha \log \pi(a' \mid s')\big)

    ``P`` is :math:`p` ``[S, A, S]``, ``R`` is :math:`r` ``[S, A]``,
    ``pi`` is :math:`\pi`, ``q`` is :math:`Q`; the inner sum is
    :func:`soft_state_value`. :math:`T^\pi` is a :math:`\gamma`-contraction
    in the sup norm, so iterating it converges to the unique soft value
    :math:`Q^\pi`.

    Parameters
    ----------
    P : np.ndarray
        ``[S, A, S]`` transition probabilities.
    R : np.ndarray
        ``[S, A]`` rewards.
    gamma : float
        Discount factor in ``[0, 1)``.
    pi : np.ndarray
        ``[S, A]`` policy.
    alpha : float
        Temperature, >= 0.
    q : np.ndarray
        ``[S, A]`` current estimate.

    Returns
    -------
    np.ndarray
        ``[S, A]`` backed-up values.

    Book: eq-soft-bellman
    """
    v = soft_state_value(q, pi, alpha)
    return R + gamma * (P @ v)


def soft_policy_evaluation(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    pi: np.ndarray,
    alpha: float,
    tol: float,
) -> np.ndarray:
    r"""Soft value :math:`Q^\pi` by iterating the soft Bellman equation.

    Math
    ----
    .. math::
        Q_{k+1} = T^\pi Q_k, \qquad Q_0 = 0, \qquad
        \lVert Q_{k+1} - Q^\pi \rVert_\infty \le
        \frac{\gamma}{1 - \gamma} \lVert Q_{k+1} - Q_k \rVert_\infty

    (see :func:`soft_bellman_backup`). Iteration stops once the right-hand
    bound is below ``tol``, so the result is within ``tol`` of the fixed
    point in every entry.

    Parameters
    ----------
    P, R, gamma : see :func:`soft_bellman_backup`.
    pi : np.ndarray
        ``[S, A]`` policy to evaluate.
    alpha : float
        Temperature, >= 0 (0 evaluates the ordinary :math:`Q^\pi`).
    tol : float
        Sup-norm accuracy, > 0.

    Returns
    -------
    np.ndarray
        ``[S, A]`` soft action values of ``pi``.

    Book: eq-soft-bellman
    """
    P, R = _check_mdp(P, R, gamma)
    pi = _check_policy(pi, R.shape)
    require(tol > 0.0, f"tol={tol}: the tolerance must be > 0.")
    q = np.zeros_like(R)
    for _ in range(_MAX_SWEEPS):
        q_next = soft_bellman_backup(P, R, gamma, pi, alpha, q)
        change = np.abs(q_next - q).max()
        q = q_next
        if gamma * change <= tol * (1.0 - gamma):
            return q
    raise RLTeachError(  # pragma: no cover - needs gamma extremely near 1
        f"soft_policy_evaluation did not reach tol={tol} in {_MAX_SWEEPS} "
        "sweeps: use a larger tol or a smaller gamma."
    )


def soft_policy_improvement(q: np.ndarray, alpha: float) -> np.ndarray:
    r"""Soft policy improvement: the Boltzmann policy of :math:`Q^\pi`.

    Math
    ----
    .. math::
        \pi'(\cdot \mid s) = \arg\min_{\pi''} D_{KL}\Big(
            \pi''(\cdot \mid s) \,\Big\Vert\,
            \frac{\exp(Q^\pi(s, \cdot) / \alpha)}{Z^\pi(s)}\Big)
            = \frac{\exp(Q^\pi(s, \cdot) / \alpha)}{Z^\pi(s)}

    In the tabular case the policy class contains every distribution, so
    the KL projection is exact and :math:`\pi'` is the :func:`soft_policy`
    of ``q``. The soft policy improvement theorem says
    :math:`Q^{\pi'}(s, a) \ge Q^\pi(s, a)` for all :math:`s, a`.

    Parameters
    ----------
    q : np.ndarray
        ``[S, A]`` soft values of the current policy.
    alpha : float
        Temperature, > 0.

    Returns
    -------
    np.ndarray
        ``[S, A]`` improved policy.

    Book: eq-soft-policy-improvement
    """
    return soft_policy(q, alpha)


def soft_policy_iteration(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    alpha: float,
    tol: float,
) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    r"""Alternate soft evaluation and soft improvement to convergence.

    Math
    ----
    .. math::
        \pi_0 = \text{uniform}, \quad
        Q_k = Q^{\pi_k}, \quad
        \pi_{k+1}(a \mid s) \propto \exp(Q_k(s, a) / \alpha)

    The iteration starts from the uniform policy and stops when two
    successive value tables differ by at most ``tol`` in every entry.
    At convergence :math:`\pi` is the optimal maximum-entropy policy and
    :math:`Q = Q^*_{soft}`, which satisfies
    :math:`V^*(s) = \alpha \log \sum_a \exp(Q^*(s, a) / \alpha)`.

    Parameters
    ----------
    P, R, gamma : see :func:`soft_bellman_backup`.
    alpha : float
        Temperature, > 0.
    tol : float
        Tolerance for each evaluation and for convergence, > 0.

    Returns
    -------
    pi : np.ndarray
        ``[S, A]`` final policy.
    q : np.ndarray
        ``[S, A]`` its soft values.
    history : list of (np.ndarray, np.ndarray)
        ``(pi_k, Q_k)`` for every evaluated policy, starting with the
        uniform one; for plotting and for checking the improvement theorem.

    Book: eq-soft-policy-improvement
    """
    _check_alpha(alpha, allow_zero=False)
    P, R = _check_mdp(P, R, gamma)
    pi = np.full(R.shape, 1.0 / R.shape[1])
    q = soft_policy_evaluation(P, R, gamma, pi, alpha, tol)
    history = [(pi, q)]
    for _ in range(_MAX_ITERATIONS):
        pi = soft_policy_improvement(q, alpha)
        q_next = soft_policy_evaluation(P, R, gamma, pi, alpha, tol)
        history.append((pi, q_next))
        converged = np.abs(q_next - q).max() <= tol
        q = q_next
        if converged:
            return pi, q, history
    raise RLTeachError(  # pragma: no cover
        f"soft_policy_iteration did not converge in {_MAX_ITERATIONS} "
        f"iterations at tol={tol}: use a larger tol."
    )


def policy_iteration(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    tol: float,
) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    r"""Ordinary policy iteration (the :math:`\alpha \to 0` limit).

    Math
    ----
    .. math::
        Q_k = Q^{\pi_k}, \qquad
        \pi_{k+1}(s) = \arg\max_a Q_k(s, a)

    Evaluation is :func:`soft_policy_evaluation` with :math:`\alpha = 0`;
    the greedy policy is one-hot ``[S, A]`` (ties go to the lowest action
    index). Stops when the greedy policy no longer changes.

    Parameters
    ----------
    P, R, gamma : see :func:`soft_bellman_backup`.
    tol : float
        Evaluation accuracy, > 0.

    Returns
    -------
    pi : np.ndarray
        ``[S, A]`` one-hot optimal policy.
    q : np.ndarray
        ``[S, A]`` its action values :math:`Q^*`.
    history : list of (np.ndarray, np.ndarray)
        ``(pi_k, Q_k)`` per iteration, starting from the uniform policy.
    """
    P, R = _check_mdp(P, R, gamma)
    n_states, n_actions = R.shape
    pi = np.full(R.shape, 1.0 / n_actions)
    history = []
    for _ in range(_MAX_ITERATIONS):
        q = soft_policy_evaluation(P, R, gamma, pi, 0.0, tol)
        history.append((pi, q))
        greedy = np.zeros_like(pi)
        greedy[np.arange(n_states), q.argmax(axis=1)] = 1.0
        if np.array_equal(greedy, pi):
            return pi, q, history
        pi = greedy
    raise RLTeachError(  # pragma: no cover
        f"policy_iteration did not converge in {_MAX_ITERATIONS} "
        "iterations: check the MDP."
    )


def _check_gamma(gamma: float) -> None:
    require(
        0.0 <= gamma < 1.0,
        f"gamma={gamma}: tabular soft iteration needs 0 <= gamma < 1.",
    )


def _check_alpha(alpha: float, allow_zero: bool) -> None:
    if allow_zero:
        require(alpha >= 0.0, f"alpha={alpha}: the temperature must be >= 0.")
    else:
        require(alpha > 0.0, f"alpha={alpha}: the temperature must be > 0.")


def _check_mdp(
    P: np.ndarray, R: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    require(
        R.ndim == 2 and P.shape == (R.shape[0], R.shape[1], R.shape[0]),
        f"P has shape {P.shape} and R {R.shape}: expected P [S, A, S] and "
        "R [S, A].",
    )
    require(
        bool(np.all(P >= 0.0)) and np.allclose(P.sum(axis=2), 1.0),
        "P[s, a, :] must be a probability distribution for every s, a.",
    )
    _check_gamma(gamma)
    return P, R


def _check_policy(pi: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    pi = np.asarray(pi, dtype=np.float64)
    require(
        pi.shape == shape,
        f"pi has shape {pi.shape}: expected [S, A] = {list(shape)}.",
    )
    require(
        bool(np.all(pi >= 0.0)) and np.allclose(pi.sum(axis=1), 1.0),
        "pi[s, :] must be a probability distribution for every s.",
    )
    return pi
