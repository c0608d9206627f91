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
    total_steps=8_000,
    hidden=128,
    lr=2.3e-3,
    batch_size=64,
    buffer_size=20_000,
    learning_starts=500,
    train_freq=1,
    target_update_every=100,
    eps_start=1.0,
    eps_final=0.05,
    eps_decay_steps=5_000,
    gamma=0.99,
    eval_every=1_000,
    eval_episodes=3,
    threshold=200.0,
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


#: seconds the graded run may take before it fails (a slow or looping
#: submission); the reference needs well under a tenth of it
GRADED_RUN_LIMIT = 600.0


def grade_cartpole_run(
    make_net: Callable[[int, int, int], torch.nn.Module],
    update: Callable[..., object],
    seed: int,
) -> tuple[bool, str]:
    """Run :func:`train_cartpole_dqn` with :data:`CARTPOLE_DQN` and say
    whether it passed, with a message for the student either way.

    An exception in the student's code, or a run longer than
    :data:`GRADED_RUN_LIMIT`, fails with a message naming it.
    """
    from rlteach.assign import _TimeUp, _where, time_limit

    budget = CARTPOLE_DQN["total_steps"]
    need = CARTPOLE_DQN["threshold"]
    try:
        with time_limit(GRADED_RUN_LIMIT):
            result = train_cartpole_dqn(
                make_net, update, seed=seed, **CARTPOLE_DQN
            )
    except _TimeUp:
        return False, (
            f"seed {seed}: the training run did not finish within "
            f"{GRADED_RUN_LIMIT:g} s"
        )
    except Exception as exc:  # the student's code raised
        return False, (
            f"seed {seed}: training raised {type(exc).__name__}"
            f"{_where(exc.__traceback__)}: {exc}"
        )
    curve = ", ".join(f"{s}: {m:.0f}" for s, m in result.evaluations)
    if result.passed:
        return True, (
            f"seed {seed}: mean return {result.best_return:.0f} at step "
            f"{result.steps} ({curve})"
        )
    return False, (
        f"seed {seed}: the greedy policy's best mean return in {budget:,} "
        f"steps was {result.best_return:.1f}; {need:g} is needed "
        f"(evaluations by step: {curve})"
    )


def _reference_ddqn_step(
    q_net, target_net, optimizer, obs, action, reward, next_obs, done, gamma
) -> torch.Tensor:
    """The update the assignment asks for, from the library's pieces."""
    from rlteach.losses import bellman_loss
    from rlteach.targets import double_q_target

    q = q_net(obs).gather(1, action.unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        y = double_q_target(
            reward, done, q_net(next_obs), target_net(next_obs), gamma
        )
    loss = bellman_loss(q, y, "huber")
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.detach()


def _ddqn_library() -> tuple:
    from rlteach.losses import bellman_loss
    from rlteach.targets import double_q_target

    return (double_q_target, bellman_loss)


DDQN_LIBRARY = _ddqn_library()


def ddqn_reference_case(seed: int, terminal: bool) -> tuple:
    """A test case for a student's Double DQN update.

    Returns ``(case, args, loss, after)``: a description, the arguments
    of ``update(q_net, target_net, optimizer, obs, action, reward,
    next_obs, done, gamma)`` (two small networks with different weights
    and SGD, lr 0.1), the loss the reference update returns on them, and
    the online parameters after the reference's step. The arguments are
    fresh: the reference ran on copies.
    """
    import copy

    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)

    def net() -> torch.nn.Module:
        return torch.nn.Sequential(
            torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3)
        )

    q_net, target_net = net(), net()  # different weights: Double matters
    target_net.requires_grad_(False)
    b = 16
    obs = torch.randn(b, 4, generator=g)
    next_obs = torch.randn(b, 4, generator=g)
    action = torch.randint(0, 3, (b,), generator=g)
    reward = 3.0 * torch.randn(b, generator=g)  # some |delta| > 1 (Huber)
    done = (
        torch.ones(b)
        if terminal
        else (torch.rand(b, generator=g) < 0.25).float()
    )
    gamma = 0.9
    ref_q, ref_t = copy.deepcopy(q_net), copy.deepcopy(target_net)
    ref_opt = torch.optim.SGD(ref_q.parameters(), lr=0.1)
    loss = _reference_ddqn_step(
        ref_q,
        ref_t,
        ref_opt,
        obs.clone(),
        action.clone(),
        reward.clone(),
        next_obs.clone(),
        done.clone(),
        gamma,
    )
    after = [p.detach().clone() for p in ref_q.parameters()]
    optimizer = torch.optim.SGD(q_net.parameters(), lr=0.1)
    what = "all terminated" if terminal else "a quarter terminated"
    case = (
        f"a batch of {b} transitions ({what}), gamma {gamma}, two 4-8-3 "
        f"networks with different weights, SGD lr 0.1 (seed {seed})"
    )
    args = (
        q_net,
        target_net,
        optimizer,
        obs,
        action,
        reward,
        next_obs,
        done,
        gamma,
    )
    return case, args, loss, after
