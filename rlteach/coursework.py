r"""The small, fixed training loops that graded coursework runs.

An end-to-end assignment asks the student for the pieces of an agent (a
network, an update) and grades them by what they learn: the grader runs
the student's pieces inside a loop the student does not write, on a fixed
seed and a fixed budget, and checks a learning threshold. The loop lives
here, in the library, so that a submission cannot change it, and so that
the test suite can prove the threshold (the reference reaches it on
several seeds, a planted bug does not).

:func:`train_cartpole_dqn` is a plain DQN loop on ``CartPole-v1``
(epsilon-greedy exploration, uniform replay, a hard target update) that
calls ``make_net`` and ``update``; everything else is the library's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from rlteach.envs.make import make_env
from rlteach.errors import require
from rlteach.replay.uniform import UniformReplay
from rlteach.training.evaluate import evaluate

__all__ = ["CartPoleResult", "CARTPOLE_DQN", "train_cartpole_dqn"]

#: The budget and settings of the graded CartPole run: the book's
#: CartPole preset, shortened (a smaller network, a shorter exploration
#: schedule, one update per step) so that the reference learns within a
#: couple of CPU minutes.
CARTPOLE_DQN = dict(
    total_steps=12_000,
    hidden=64,
    lr=1e-3,
    batch_size=64,
    buffer_size=20_000,
    learning_starts=500,
    train_freq=1,
    target_update_every=200,
    eps_start=1.0,
    eps_final=0.05,
    eps_decay_steps=4_000,
    gamma=0.99,
    eval_every=1_000,
    eval_episodes=3,
    threshold=400.0,
)


@dataclass
class CartPoleResult:
    """What a graded run reached."""

    seed: int
    steps: int
    best_return: float
    passed: bool
    seconds: float
    evaluations: list[tuple[int, float]] = field(default_factory=list)


def train_cartpole_dqn(
    make_net: Callable[[int, int, int], torch.nn.Module],
    update: Callable[..., object],
    *,
    seed: int,
    total_steps: int,
    hidden: int,
    lr: float,
    batch_size: int,
    buffer_size: int,
    learning_starts: int,
    train_freq: int,
    target_update_every: int,
    eps_start: float,
    eps_final: float,
    eps_decay_steps: int,
    gamma: float,
    eval_every: int,
    eval_episodes: int,
    threshold: float,
    stop_when_passed: bool = True,
) -> CartPoleResult:
    r"""Train ``make_net``'s network with ``update`` on CartPole-v1.

    Parameters
    ----------
    make_net : callable
        ``make_net(obs_dim, n_actions, hidden)`` returns the Q-network, a
        module mapping observations ``[B, 4]`` to Q-values ``[B, 2]``.
        It is called twice: the online network and the target network
        (which gets the online weights).
    update : callable
        ``update(q_net, target_net, optimizer, obs, action, reward,
        next_obs, done, gamma)``: one gradient step on a batch (``obs``,
        ``next_obs`` float ``[B, 4]``, ``action`` int64 ``[B]``,
        ``reward``, ``done`` float ``[B]``, ``done`` the terminated flag).
    seed : int
        Seeds torch, the environment, exploration and replay: the same
        seed gives the same run on CPU.
    total_steps, ..., threshold
        The budget and settings (:data:`CARTPOLE_DQN` holds the graded
        ones). Every ``eval_every`` steps the greedy policy plays
        ``eval_episodes`` episodes; the run passes when one such mean
        return reaches ``threshold``.
    stop_when_passed : bool
        End the run at the first evaluation that passes (the grade does
        not depend on what comes after).

    Returns
    -------
    CartPoleResult
        Steps taken, the best mean evaluation return, whether it passed,
        the evaluations, the wall time.
    """
    require(total_steps > learning_starts, "total_steps <= learning_starts")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = make_env("CartPole-v1", seed=seed)
    eval_env = make_env("CartPole-v1", seed=seed + 10_000)
    obs_dim = int(env.observation_space.shape[0])
    n_actions = int(env.action_space.n)
    q_net = make_net(obs_dim, n_actions, hidden)
    target_net = make_net(obs_dim, n_actions, hidden)
    target_net.load_state_dict(q_net.state_dict())
    target_net.requires_grad_(False)
    optimizer = torch.optim.Adam(q_net.parameters(), lr=lr)
    replay = UniformReplay(
        buffer_size, (obs_dim,), np.float32, (), np.int64, 1, gamma, seed
    )

    def greedy(o: np.ndarray) -> int:
        with torch.no_grad():
            x = torch.as_tensor(o, dtype=torch.float32).unsqueeze(0)
            return int(q_net(x).argmax(dim=1)[0])

    start = time.perf_counter()
    evaluations: list[tuple[int, float]] = []
    obs, _ = env.reset(seed=seed)
    step, best = 0, -np.inf
    while step < total_steps:
        frac = min(1.0, max(0, step - learning_starts) / eps_decay_steps)
        eps = eps_start + frac * (eps_final - eps_start)
        if step < learning_starts or rng.random() < eps:
            action = int(rng.integers(n_actions))
        else:
            action = greedy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        replay.add(obs, action, float(reward), next_obs, terminated, truncated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
        step += 1
        if step > learning_starts and step % train_freq == 0:
            b = replay.sample(batch_size)
            update(
                q_net,
                target_net,
                optimizer,
                b.obs.float(),
                b.action.long(),
                b.reward,
                b.next_obs.float(),
                b.done,
                gamma,
            )
        if step % target_update_every == 0:
            target_net.load_state_dict(q_net.state_dict())
        if step % eval_every == 0 and step > learning_starts:
            mean, _, _ = evaluate(eval_env, greedy, eval_episodes, seed + step)
            evaluations.append((step, mean))
            best = max(best, mean)
            if stop_when_passed and best >= threshold:
                break
    env.close()
    eval_env.close()
    return CartPoleResult(
        seed=seed,
        steps=step,
        best_return=float(best),
        passed=bool(best >= threshold),
        seconds=time.perf_counter() - start,
        evaluations=evaluations,
    )
