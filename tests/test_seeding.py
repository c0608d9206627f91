"""Random streams and the evaluation protocol: independent streams from one
seed, same seed same run, evaluation epsilon, cut evaluation episodes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from rlteach import RLTeachError
from rlteach.agents import ddpg, dqn, sac
from rlteach.envs import make_env
from rlteach.training.evaluate import evaluate, evaluate_episodes
from rlteach.training.run import read_log
from rlteach.training.seeding import STREAMS, seed_streams
from tests import continuous
from tests.test_dqn import tiny


def _draws(rng: np.random.Generator) -> list[int]:
    return rng.integers(0, 2**62, size=8).tolist()


def test_streams_differ_and_repeat():
    s = seed_streams(3)
    assert STREAMS == ("env", "agent", "replay", "evaluation")
    draws = [_draws(np.random.default_rng(getattr(s, n))) for n in STREAMS]
    draws.append(_draws(np.random.default_rng(3)))  # the old shared stream
    assert len({tuple(d) for d in draws}) == len(draws)
    assert s.env_seed != s.eval_seed
    again = seed_streams(3)
    assert _draws(again.agent_rng()) == _draws(s.agent_rng())
    assert (again.env_seed, again.eval_seed) == (s.env_seed, s.eval_seed)
    other = seed_streams(4)
    assert _draws(other.agent_rng()) != _draws(s.agent_rng())
    assert other.env_seed != s.env_seed
    # a new evaluation generator starts the same stream afresh
    assert _draws(s.eval_rng()) == _draws(s.eval_rng())
    with pytest.raises(RLTeachError, match="seed must be an integer >= 0"):
        seed_streams(-1)


def test_dqn_exploration_and_replay_draw_from_different_streams(tmp_path):
    cfg = tiny(tmp_path, seed=0)
    agent = dqn.DQNAgent(cfg, (4,), 2)
    space = make_env("CartPole-v1").observation_space
    replay = dqn.make_replay(cfg, space, atari=False)
    streams = seed_streams(0)
    assert _draws(agent.rng) == _draws(streams.agent_rng())
    assert _draws(replay.rng) == _draws(np.random.default_rng(streams.replay))
    # before, both were default_rng(seed): the j-th warm-up action was a
    # function of the j-th sampled index
    agent, replay = (
        dqn.DQNAgent(cfg, (4,), 2),
        dqn.make_replay(cfg, space, atari=False),
    )
    assert _draws(agent.rng) != _draws(replay.rng)


@pytest.mark.parametrize("module", [sac, ddpg])
def test_continuous_agents_use_the_agent_and_replay_streams(tmp_path, module):
    cfg = continuous.tiny(module, tmp_path, seed=5)
    agent_cls = sac.SACAgent if module is sac else ddpg.DDPGAgent
    agent = agent_cls(cfg, 3, 1)
    assert _draws(agent.rng) == _draws(seed_streams(5).agent_rng())
    replay = sac.make_replay(cfg, 3, 1)
    assert _draws(replay.rng) == _draws(
        np.random.default_rng(seed_streams(5).replay)
    )


def test_same_seed_same_run_other_seed_other_run(tmp_path):
    def returns(seed, name):
        cfg = tiny(tmp_path / name, seed=seed, eval_epsilon=0.2)
        rows = read_log(dqn.train(cfg).run_dir / "log.csv")
        return [(r["episode_return"], r["eval_mean"], r["loss"]) for r in rows]

    first = returns(1, "a")
    assert returns(1, "b") == first
    assert returns(2, "c") != first


class _ActionLog(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(int(action))
        return self.env.step(action)


def test_evaluation_epsilon_takes_random_actions_from_its_stream():
    env = _ActionLog(make_env("CartPole-v1", for_eval=True))
    calls = []

    def policy(obs):
        calls.append(1)
        return 0

    a = evaluate_episodes(
        env, policy, 3, seed=7, epsilon=1.0, rng=np.random.default_rng(1)
    )
    assert not calls  # every action was random, drawn from the rng given
    rng = np.random.default_rng(1)
    want = []
    for _ in env.actions:
        assert rng.random() < 1.0
        want.append(int(rng.integers(2)))
    assert env.actions == want
    b = evaluate_episodes(
        env, policy, 3, seed=7, epsilon=1.0, rng=np.random.default_rng(1)
    )
    assert a == b
    # epsilon 0 (the default) never draws: the policy acts every step
    greedy = evaluate_episodes(env, policy, 3, seed=7)
    assert len(calls) == sum(greedy.lengths)
    half = evaluate_episodes(env, policy, 20, seed=7, epsilon=0.5)
    assert 0 < len(calls) - sum(greedy.lengths) < sum(half.lengths)
    with pytest.raises(RLTeachError, match="discrete actions"):
        evaluate_episodes(
            make_env("Pendulum-v1"), lambda o: np.zeros(1), 1, 0, epsilon=0.1
        )
    with pytest.raises(RLTeachError, match="epsilon"):
        evaluate(env, policy, 1, 0, epsilon=1.5)


def test_cut_episodes_are_counted():
    env = make_env("CartPole-v1", for_eval=True)
    # pushing left ends the game (the pole falls) in about ten steps
    done = evaluate_episodes(env, lambda o: 0, 2, seed=0)
    assert done.n_cut == 0 and max(done.lengths) < 20
    capped = evaluate_episodes(env, lambda o: 0, 2, seed=0, max_steps=4)
    assert capped.cut == [True, True] and capped.lengths == [4, 4]
    # the env's own time limit ends an episode; it is not a cut
    limited = make_env("CartPole-v1", for_eval=True, max_episode_steps=3)
    timed = evaluate_episodes(limited, lambda o: 0, 2, seed=0)
    assert timed.n_cut == 0 and timed.lengths == [3, 3]
    assert (timed.mean, timed.std) == (3.0, 0.0)
    both = evaluate_episodes(limited, lambda o: 0, 2, seed=0, max_steps=3)
    assert both.n_cut == 0
    assert evaluate_episodes(limited, lambda o: 0, 1, 0, max_steps=2).cut == [
        True
    ]


def test_dqn_log_says_when_evaluation_episodes_were_cut(tmp_path):
    cfg = tiny(tmp_path, eval_episodes=2, eval_max_steps=5)
    rows = read_log(dqn.train(cfg).run_dir / "log.csv")
    evals = [r for r in rows if r["eval_mean"]]
    assert evals and all(r["eval_cut"] == "2" for r in evals)
    assert all(float(r["eval_mean"]) <= 5 for r in evals)
    rows = read_log(dqn.train(tiny(tmp_path / "full")).run_dir / "log.csv")
    assert all(r["eval_cut"] == "0" for r in rows if r["eval_mean"])


def test_evaluation_protocol_defaults_and_checks():
    cfg = dqn.make_config("pong")
    assert cfg.eval_epsilon == 0.0  # the seed: greedy play
    assert cfg.eval_max_steps == 4_500  # Nature DQN's 5 minutes
    assert dqn.make_config("cartpole").eval_epsilon == 0.0
    for bad in (dict(eval_epsilon=-0.1), dict(eval_epsilon=2.0)):
        with pytest.raises(RLTeachError, match="eval_epsilon"):
            dqn.make_config("cartpole", **bad).validate()
    with pytest.raises(RLTeachError, match="eval_max_steps"):
        dqn.make_config("cartpole", eval_max_steps=0).validate()


def test_evaluation_sums_the_info_terms_of_each_episode():
    env = make_env("Hopper-v5", for_eval=True)
    terms = ("reward_forward", "reward_ctrl", "reward_survive")
    push = np.full(env.action_space.shape, 0.7, dtype=np.float32)
    out = evaluate_episodes(env, lambda o: push, 3, seed=5, sums=terms)
    assert set(out.sums) == set(terms)
    assert all(len(out.sums[t]) == 3 for t in terms)
    # Hopper-v5's reward is these three terms: their sums give the return
    total = np.sum([out.sums[t] for t in terms], axis=0)
    np.testing.assert_allclose(total, out.returns, rtol=1e-9)
    # the healthy bonus is 1 a step, but not on the last: the pushed hopper
    # falls well before the time limit, and the step it falls on is unhealthy
    assert max(out.lengths) < 100
    np.testing.assert_allclose(
        out.sums["reward_survive"], np.array(out.lengths) - 1
    )
    assert max(out.sums["reward_ctrl"]) < 0  # torque costs
    assert evaluate_episodes(env, lambda o: push, 1, seed=5).sums == {}
    with pytest.raises(RLTeachError, match="no 'reward_nothing'"):
        evaluate_episodes(env, lambda o: push, 1, 5, sums=("reward_nothing",))
