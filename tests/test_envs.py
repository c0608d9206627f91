"""Environments: the seed's Atari wrappers, MuJoCo rescaling, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.spaces import Box
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import (
    AtariPreprocessing,
    FrameStackObservation,
    RecordEpisodeStatistics,
    RescaleAction,
    TimeLimit,
    TransformReward,
)

from rlteach.envs import (
    AgentStepLimit,
    EpisodicLife,
    FireReset,
    check_box,
    check_discrete,
    is_atari,
    make_atari,
    make_env,
    make_mujoco,
)
from rlteach.errors import RLTeachError


def _wrappers(env):
    """Wrapper classes from the outside in, down to the raw ALE env."""
    kinds = []
    while isinstance(env, gym.Wrapper):
        kinds.append(type(env))
        env = env.env
    return kinds


def _ale(env):
    return env.unwrapped.ale


# ---------------------------------------------------------------- Atari


def test_pong_obs_shape_dtype_and_render():
    env = make_env("PongNoFrameskip-v4", seed=0, render_mode="rgb_array")
    obs, _ = env.reset()
    assert env.observation_space == Box(0, 255, (4, 84, 84), np.uint8)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    obs, reward, *_ = env.step(env.action_space.sample())
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert env.action_space.n == 6
    # the original colour frame passes through every wrapper
    frame = env.render()
    assert frame.shape == (210, 160, 3) and frame.dtype == np.uint8


def test_frame_stack_shifts_oldest_out():
    env = make_env("PongNoFrameskip-v4", seed=1)
    obs, _ = env.reset()
    frames = [obs]
    for _ in range(6):
        frames.append(env.step(env.action_space.sample())[0])
    for prev, cur in zip(frames[:-1], frames[1:], strict=True):
        np.testing.assert_array_equal(cur[:3], prev[1:])


def test_wrapper_order_train_and_eval():
    train = make_env("BreakoutNoFrameskip-v4", seed=0)
    assert _wrappers(train)[:7] == [
        TransformReward,
        FrameStackObservation,
        FireReset,
        EpisodicLife,
        RecordEpisodeStatistics,
        AgentStepLimit,
        AtariPreprocessing,
    ]
    evaluation = make_env("BreakoutNoFrameskip-v4", seed=0, for_eval=True)
    assert _wrappers(evaluation)[:5] == [
        FrameStackObservation,
        FireReset,
        RecordEpisodeStatistics,
        AgentStepLimit,
        AtariPreprocessing,
    ]
    pre = train
    while not isinstance(pre, AtariPreprocessing):
        pre = pre.env
    assert (pre.noop_max, pre.frame_skip, pre.screen_size) == (30, 4, (84, 84))
    assert pre.grayscale_obs and not pre.terminal_on_life_loss


@pytest.mark.parametrize(
    "env_id,sticky",
    [
        ("PongNoFrameskip-v4", 0.0),
        ("BoxingNoFrameskip-v4", 0.0),
        ("ALE/Pong-v5", 0.25),
    ],
)
def test_frameskip_one_and_sticky_actions(env_id, sticky):
    env = make_env(env_id, seed=0)
    assert env.unwrapped._frameskip == 1
    ale = _ale(env)
    assert ale.getFloat("repeat_action_probability") == pytest.approx(sticky)
    # the time limit is ours alone: ALE's own frame cap is off
    assert ale.getInt("max_num_frames_per_episode") == 0
    off = make_env(env_id, seed=0, repeat_action_probability=0.0)
    assert _ale(off).getFloat("repeat_action_probability") == 0.0
    assert is_atari(env_id)


def test_episodic_life_ends_episode_but_not_game():
    env = make_env("BreakoutNoFrameskip-v4", seed=0)
    env.action_space.seed(0)
    env.reset()
    assert _ale(env).lives() == 5
    losses = 0
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not truncated
        if not terminated:
            continue
        if info["game_over"]:
            break
        losses += 1
        lives, frame = _ale(env).lives(), info["episode_frame_number"]
        assert lives == 5 - losses
        assert "episode" not in info  # the game is not over
        env.reset()
        # a pseudo-reset: same game, one life less, frames keep counting
        assert _ale(env).lives() == lives
        assert _ale(env).getEpisodeFrameNumber() > frame
    else:
        pytest.fail("Breakout game did not end in 1000 random steps")
    assert losses == 4
    assert _ale(env).lives() == 0 and "episode" in info
    env.reset()
    assert _ale(env).lives() == 5  # a real reset after game over


def test_episodic_life_reset_without_lost_life_is_real():
    env = make_env("BreakoutNoFrameskip-v4", seed=0)
    for _ in range(20):
        env.step(0)
    frame = _ale(env).getEpisodeFrameNumber()
    assert frame > 4 * 20  # more than any reset's no-ops and FIRE press
    env.reset(seed=1)  # no life was lost: the seed is honoured
    assert _ale(env).getEpisodeFrameNumber() < frame
    assert _ale(env).lives() == 5


def test_eval_env_plays_through_lost_lives():
    env = make_env("BreakoutNoFrameskip-v4", seed=0, for_eval=True)
    env.action_space.seed(0)
    env.reset()
    for _ in range(1000):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        if terminated:
            break
        assert "game_over" not in info
    assert terminated and _ale(env).lives() == 0
    assert "episode" in info


def test_reward_clipped_in_training_not_in_eval():
    # same seed, same actions: the two envs play the same game until the
    # first lost life; training sees sign(r), evaluation the game points
    train = make_env("SpaceInvadersNoFrameskip-v4", seed=3)
    evaluation = make_env("SpaceInvadersNoFrameskip-v4", seed=3, for_eval=True)
    rng = np.random.default_rng(0)
    train_r, eval_r = [], []
    for _ in range(250):
        action = int(rng.integers(train.action_space.n))
        obs_t, r_t, term_t, *_ = train.step(action)
        obs_e, r_e, *_ = evaluation.step(action)
        np.testing.assert_array_equal(obs_t, obs_e)
        train_r.append(r_t)
        eval_r.append(r_e)
        if term_t:
            break
    train_r, eval_r = np.array(train_r), np.array(eval_r)
    assert eval_r.max() > 1  # invaders are worth 5 to 30 points
    np.testing.assert_array_equal(train_r, np.sign(eval_r))
    assert set(np.unique(train_r)) <= {-1.0, 0.0, 1.0}


def test_fire_reset_serves_the_ball():
    # Breakout serves no ball until FIRE: with NOOPs only, a life is lost
    # only if FireReset pressed FIRE at reset.
    env = make_env("BreakoutNoFrameskip-v4", seed=0)
    env.reset()
    for _ in range(300):
        _, _, terminated, *_ = env.step(0)
        if terminated:
            break
    assert terminated and _ale(env).lives() == 4
    raw = gym.make("BreakoutNoFrameskip-v4")
    raw = AtariPreprocessing(raw, noop_max=0)
    raw.reset(seed=0)
    for _ in range(300):
        raw.step(0)
    assert _ale(raw).lives() == 5


class _ActionLog(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(int(action))
        return self.env.step(action)


def test_fire_reset_presses_fire_then_action_2():
    # as baselines' FireResetEnv, which the seed's list names
    log = _ActionLog(AtariPreprocessing(gym.make("BreakoutNoFrameskip-v4")))
    env = FireReset(log)
    env.reset(seed=0)
    assert log.actions == [1, 2]
    env.step(3)
    env.reset(seed=1)
    assert log.actions == [1, 2, 3, 1, 2]


def _steps_to_first_lost_life(seed):
    env = make_env("BreakoutNoFrameskip-v4", seed=seed)
    for n in range(1, 1000):
        _, _, terminated, _, info = env.step(0)
        if terminated:
            assert not info["game_over"] and _ale(env).lives() == 4
            return n
    pytest.fail("no life lost in 1000 NOOP steps")


def test_life_lost_on_the_truncating_step_is_terminal():
    n = _steps_to_first_lost_life(seed=0)
    # the time limit also counts the FIRE and action-2 presses at reset
    env = make_env("BreakoutNoFrameskip-v4", seed=0, max_episode_steps=n + 2)
    for _ in range(n - 1):
        assert env.step(0)[2:4] == (False, False)
    _, _, terminated, truncated, info = env.step(0)
    assert (terminated, truncated) == (True, True)  # as baselines / SB3
    assert not info["game_over"]  # the game itself goes on
    assert _ale(env).lives() == 4
    env.reset()  # after a truncation the reset is a real one
    assert _ale(env).lives() == 5


def _wrapper_kinds(env):
    return [type(w) for w in _wrappers_objs(env)]


@pytest.mark.parametrize("for_eval", [False, True], ids=["train", "eval"])
@pytest.mark.parametrize(
    "env_id",
    [
        "PongNoFrameskip-v4",
        "BreakoutNoFrameskip-v4",
        "FreewayNoFrameskip-v4",
        "ALE/Pong-v5",
        "CartPole-v1",
        "Pendulum-v1",
        "InvertedPendulum-v5",
        "Hopper-v5",
    ],
)
def test_gymnasium_check_env_and_spec_rebuild(env_id, for_eval):
    env = make_env(env_id, seed=0, for_eval=for_eval)
    # human rendering needs a display, classic control's needs pygame
    # (the book draws those itself): rgb_array is checked below
    check_env(env, skip_render_check=True)
    pixels = is_atari(env_id) or env_id.endswith("-v5")
    again = env.spec.make(render_mode="rgb_array" if pixels else None)
    assert _wrapper_kinds(again) == _wrapper_kinds(env)
    if pixels:
        again.reset(seed=0)
        assert again.render().ndim == 3
    env.action_space.seed(1)
    actions = [env.action_space.sample() for _ in range(15)]
    rollouts = []
    for e in (env, again):
        obs = [e.reset(seed=5)[0]]
        obs += [e.step(a)[0] for a in actions]
        rollouts.append(np.stack(obs))
    np.testing.assert_array_equal(rollouts[0], rollouts[1])


def test_fire_reset_only_for_fire_games():
    env = make_env("FreewayNoFrameskip-v4", seed=0)  # NOOP, UP, DOWN
    assert FireReset not in _wrappers(env)
    with pytest.raises(RLTeachError, match="action 1 is FIRE"):
        FireReset(gym.make("FreewayNoFrameskip-v4"))


def test_time_limit_counts_agent_steps():
    env = make_env("PongNoFrameskip-v4", seed=0, max_episode_steps=10)
    env.reset()
    # the FIRE and action-2 presses at reset are agent steps too
    steps = [env.step(0) for _ in range(8)]
    assert [s[3] for s in steps] == [False] * 7 + [True]
    # truncation is not game over
    assert not steps[-1][2] and not steps[-1][4]["game_over"]
    default = make_atari("PongNoFrameskip-v4", max_episode_steps=None)
    limit = next(
        w for w in _wrappers_objs(default) if isinstance(w, TimeLimit)
    )
    assert limit._max_episode_steps == 27_000


def _wrappers_objs(env):
    out = []
    while isinstance(env, gym.Wrapper):
        out.append(env)
        env = env.env
    return out


def test_make_atari_errors():
    with pytest.raises(RLTeachError, match="not an Atari"):
        make_atari("CartPole-v1")
    with pytest.raises(RLTeachError, match="obs_type"):
        make_atari("PongNoFrameskip-v4", obs_type="ram")
    with pytest.raises(RLTeachError, match="repeat_action_probability"):
        make_atari("ALE/Pong-v5", repeat_action_probability=2.0)


@pytest.mark.parametrize("env_id", ["ALE/Pong-v5", "BreakoutNoFrameskip-v4"])
def test_atari_seeded_resets_reproducible(env_id):
    def rollout():
        env = make_env(env_id, seed=7)
        obs = [env.reset(seed=7)[0]]
        for _ in range(40):
            obs.append(env.step(env.action_space.sample())[0])
        return np.stack(obs)

    np.testing.assert_array_equal(rollout(), rollout())


# --------------------------------------------------- make_env and errors


def test_unknown_id_suggests_close_match():
    msg = "unknown environment 'CartPole-v2'; did you mean CartPole-v1?"
    with pytest.raises(RLTeachError, match=msg):
        make_env("CartPole-v2")
    with pytest.raises(RLTeachError, match="did you mean PongNoFrameskip-v4"):
        make_env("pongnoframeskip-v4")
    with pytest.raises(RLTeachError, match="pprint_registry"):
        make_env("xyzzy")


@pytest.mark.parametrize("env_id", ["Hopper-v2", "HalfCheetah-v3", "Ant-v3"])
def test_retired_mujoco_versions(env_id):
    name = env_id.split("-")[0]
    with pytest.raises(RLTeachError, match=rf"mujoco-py.*use {name}-v5"):
        make_env(env_id)


def test_bad_kwargs_are_user_errors():
    with pytest.raises(RLTeachError, match="cannot make CartPole-v1"):
        make_env("CartPole-v1", foo=1)


def test_classic_control_and_time_limit_default():
    env = make_env("CartPole-v1", seed=0, max_episode_steps=None)
    assert env.spec.max_episode_steps == 500
    env = make_env("CartPole-v1", seed=0, max_episode_steps=30)
    assert env.spec.max_episode_steps == 30
    assert not is_atari("CartPole-v1")


def test_classic_control_seeded_resets():
    a, b, c = (make_env("CartPole-v1", seed=s) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.reset(seed=5)[0], b.reset(seed=5)[0])
    assert not np.array_equal(a.reset(seed=5)[0], c.reset(seed=6)[0])
    samples = [make_env("CartPole-v1", seed=5).action_space.sample()]
    samples.append(make_env("CartPole-v1", seed=5).action_space.sample())
    assert samples[0] == samples[1]


def test_check_discrete():
    check_discrete(make_env("CartPole-v1"), "dqn")
    msg = (
        r"DQN needs a discrete action space; Pendulum-v1 has Box\(.*\)\. "
        r"Use sac, ddpg or td3\."
    )
    with pytest.raises(RLTeachError, match=msg):
        check_discrete(make_env("Pendulum-v1"), "dqn")


class _UnboundedEnv(gym.Env):
    observation_space = Box(-1.0, 1.0, (2,), np.float32)
    action_space = Box(-np.inf, np.inf, (1,), np.float32)


def test_check_box():
    check_box(make_env("Pendulum-v1"), "sac")
    with pytest.raises(RLTeachError, match=r"SAC needs a continuous.*dqn"):
        check_box(make_env("CartPole-v1"), "sac")
    with pytest.raises(RLTeachError, match="bounded Box.*infinite"):
        check_box(_UnboundedEnv(), "ddpg")


# -------------------------------------------------------------- MuJoCo


def test_hopper_v5_acts_in_unit_box():
    env = make_env("Hopper-v5", seed=0)
    assert env.action_space == Box(-1.0, 1.0, (3,), np.float32)
    obs, _ = env.reset()
    assert obs.shape == (11,)
    action = np.array([1.0, -1.0, 0.5], dtype=np.float32)
    env.step(action)
    np.testing.assert_allclose(env.unwrapped.data.ctrl, action)


def test_mujoco_actions_rescaled_to_native_bounds():
    env = make_mujoco("InvertedPendulum-v5", seed=0)  # native [-3, 3]
    assert isinstance(env, RescaleAction)
    assert env.action_space == Box(-1.0, 1.0, (1,), np.float32)
    env.step(np.array([0.5], dtype=np.float32))
    np.testing.assert_allclose(env.unwrapped.data.ctrl, [1.5])
    env.step(np.array([-1.0], dtype=np.float32))
    np.testing.assert_allclose(env.unwrapped.data.ctrl, [-3.0])
    with pytest.raises(RLTeachError, match="not a MuJoCo"):
        make_mujoco("CartPole-v1")


def test_classic_box_actions_rescaled():
    env = make_env("Pendulum-v1", seed=0)  # native [-2, 2]
    assert env.action_space == Box(-1.0, 1.0, (1,), np.float32)
    env.step(np.array([0.5], dtype=np.float32))
    assert env.unwrapped.last_u == pytest.approx(1.0)


def test_mujoco_seeded_resets_reproducible():
    a = make_env("Hopper-v5", seed=3)
    b = make_env("Hopper-v5", seed=3)
    np.testing.assert_array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0])
    assert np.array_equal(a.action_space.sample(), b.action_space.sample())
