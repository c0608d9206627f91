"""The SAC agent: configs, presets, updates, options, checkpoints."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlteach import RLTeachError
from rlteach.agents import load_agent, sac
from rlteach.training.run import read_log
from tests import continuous
from tests.continuous import filled_replay, params


def tiny(tmp_path, **overrides):
    return continuous.tiny(sac, tmp_path, **overrides)


# -- configs ------------------------------------------------------------


def test_seed_preset_is_section_4_2_1():
    cfg = sac.make_config("seed")
    assert cfg.lr == 3e-4 and cfg.gamma == 0.99 and cfg.batch_size == 32
    assert cfg.buffer_size == 1_000_000 and cfg.tau == 0.005
    assert cfg.alpha == 0.2 and cfg.learning_starts == 10_000
    assert cfg.target_update == "soft" and cfg.hidden == (256, 256)
    assert cfg.eval_every_episodes == 10 and cfg.eval_episodes == 10
    assert sac.make_config("standard").batch_size == 256
    pend = sac.make_config("pendulum")
    assert pend.env_id == "Pendulum-v1" and pend.alpha == "auto"
    assert sac.SAC_PRESETS is sac.PRESETS
    for name in sac.SAC_PRESETS:
        sac.make_config(name).validate()


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(alpha=0.0), "alpha"),
        (dict(alpha=-0.1), "alpha"),
        (dict(alpha="learned"), "alpha"),
        (dict(alpha_init=0.0), "alpha_init"),
        (dict(tau=0.0), "tau"),
        (dict(tau=1.5), "tau"),
        (dict(target_update="sometimes"), "target_update"),
        (dict(target_update_every=0), "target_update_every"),
        (dict(n_step=0), "n_step"),
        (dict(batch_size=64, buffer_size=32), "batch_size"),
        (dict(gamma=1.5), "gamma"),
        (dict(lr=0.0), "lr"),
        (dict(log_std_bounds=(2.0, -20.0)), "log_std_bounds"),
        (dict(device="tpu"), "device"),
        (dict(eval_every_episodes=0), "eval_every_episodes"),
        (dict(hidden=()), "hidden"),
        (dict(target_entropy=math.inf), "target_entropy"),
    ],
)
def test_bad_config_names_the_field(overrides, field):
    with pytest.raises(RLTeachError, match=field):
        sac.make_config("seed", **overrides).validate()


def test_unknown_preset_and_field():
    with pytest.raises(RLTeachError, match="preset"):
        sac.make_config("hopper-fast")
    with pytest.raises(RLTeachError, match="temperature"):
        sac.make_config("seed", temperature=0.1)


def test_sac_refuses_discrete_actions(tmp_path):
    with pytest.raises(RLTeachError, match="continuous"):
        sac.train(tiny(tmp_path, env_id="CartPole-v1"))


class _UnboundedEnv(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, True, {}


def test_sac_refuses_unbounded_actions(tmp_path):
    env_id = "RLTeachUnboundedTest-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_UnboundedEnv)
    with pytest.raises(RLTeachError, match="bounded"):
        sac.train(tiny(tmp_path, env_id=env_id))
    with pytest.raises(RLTeachError, match="unbounded"):
        sac.action_bounds(1, [-np.inf], [np.inf])


# -- the agent ----------------------------------------------------------


def test_target_entropy_defaults_to_minus_action_dim():
    cfg = sac.make_config("seed", alpha="auto", hidden=(8,))
    assert sac.SACAgent(cfg, 11, 3).target_entropy == -3.0
    cfg = dataclasses.replace(cfg, target_entropy=-1.5)
    assert sac.SACAgent(cfg, 11, 3).target_entropy == -1.5


def test_update_returns_named_metrics_and_moves_all_parts(tmp_path):
    cfg = tiny(tmp_path, alpha="auto", alpha_init=0.5)
    torch.manual_seed(0)
    agent = sac.SACAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    before_pi, before_q = params(agent.policy), params(agent.critic)
    before_target = params(agent.critic_target)
    metrics = agent.update(replay.sample(cfg.batch_size))
    assert metrics.shape == (len(agent.metric_names),)
    assert torch.isfinite(metrics).all()
    named = dict(zip(agent.metric_names, metrics.tolist(), strict=True))
    assert named["alpha"] == pytest.approx(0.5)  # the alpha used
    for old, new in zip(before_pi, params(agent.policy), strict=True):
        assert not torch.equal(old, new)
    for old, new in zip(before_q, params(agent.critic), strict=True):
        assert not torch.equal(old, new)
    # soft target: tau of the way from the old target to the new critic
    tau = cfg.tau
    for old_t, new_q, new_t in zip(
        before_target,
        params(agent.critic),
        params(agent.critic_target),
        strict=True,
    ):
        torch.testing.assert_close(new_t, (1 - tau) * old_t + tau * new_q)
    assert agent.alpha.item() != pytest.approx(0.5)
    assert agent.gradient_steps == 1


def test_twin_critics_have_their_own_targets():
    cfg = sac.make_config("seed", hidden=(16,))
    torch.manual_seed(0)
    agent = sac.SACAgent(cfg, 3, 1)
    target = agent.critic_target.state_dict()
    online = agent.critic.state_dict()
    for key in online:
        torch.testing.assert_close(target[key], online[key])
    w1, w2 = online["q1.net.0.weight"], online["q2.net.0.weight"]
    assert not torch.equal(w1, w2)
    assert all(not p.requires_grad for p in agent.critic_target.parameters())


def test_hard_target_update_copies_every_c_steps(tmp_path):
    cfg = tiny(tmp_path, target_update="hard", target_update_every=3)
    torch.manual_seed(0)
    agent = sac.SACAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    initial = params(agent.critic_target)
    for _ in range(2):
        agent.update(replay.sample(cfg.batch_size))
        for a, b in zip(initial, params(agent.critic_target), strict=True):
            assert torch.equal(a, b)
    agent.update(replay.sample(cfg.batch_size))
    for a, b in zip(
        params(agent.critic), params(agent.critic_target), strict=True
    ):
        assert torch.equal(a, b)


def test_fixed_alpha_stays_fixed(tmp_path):
    cfg = tiny(tmp_path, alpha=0.05)
    agent = sac.SACAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    for _ in range(3):
        metrics = agent.update(replay.sample(cfg.batch_size))
    assert agent.alpha_optimizer is None
    assert agent.alpha.item() == pytest.approx(0.05)
    named = dict(zip(agent.metric_names, metrics.tolist(), strict=True))
    assert named["alpha"] == pytest.approx(0.05) and named["alpha_loss"] == 0


def test_learned_alpha_follows_the_entropy_gap(tmp_path):
    # A high target entropy (policy below it) raises alpha; a very low
    # one (policy above it) lowers alpha.
    for target, direction in [(5.0, 1), (-50.0, -1)]:
        cfg = tiny(tmp_path, alpha="auto", target_entropy=target, lr=1e-2)
        torch.manual_seed(0)
        agent = sac.SACAgent(cfg, 3, 1)
        replay = filled_replay(cfg)
        for _ in range(5):
            agent.update(replay.sample(cfg.batch_size))
        assert direction * (agent.alpha.item() - 1.0) > 0


def test_act_is_in_env_bounds_and_deterministic_when_evaluating():
    cfg = sac.make_config("seed", hidden=(16,))
    torch.manual_seed(0)
    agent = sac.SACAgent(cfg, 3, 2, [-2.0, 0.0], [2.0, 10.0])
    obs = np.array([0.1, -0.3, 0.5], np.float32)
    for _ in range(20):
        a = agent.act(obs, explore=True)
        assert a.shape == (2,)
        assert -2 <= a[0] <= 2 and 0 <= a[1] <= 10
    a1, a2 = agent.act(obs, explore=False), agent.act(obs, explore=False)
    np.testing.assert_array_equal(a1, a2)
    u = agent.policy_action(obs, explore=False)
    np.testing.assert_allclose(a1, [2 * u[0], 5 * (u[1] + 1)], rtol=1e-6)


def test_noisy_option_puts_noisy_layers_in_every_network():
    from rlteach.nets.noisy import NoisyLinear

    cfg = sac.make_config("seed", hidden=(16,), noisy=True, sigma0=0.3)
    agent = sac.SACAgent(cfg, 3, 1)
    for net in (agent.policy, agent.critic, agent.critic_target):
        layers = [m for m in net.modules() if isinstance(m, NoisyLinear)]
        assert layers and all(m.sigma0 == 0.3 for m in layers)


# -- training runs --------------------------------------------------------


def test_tiny_run_writes_log_with_seed_metrics(tmp_path):
    record = sac.train(tiny(tmp_path, alpha="auto"))
    assert record.steps == 300 and record.episodes == 6
    assert record.eval_steps == [100, 200, 300]
    assert all(np.isfinite(record.eval_means))
    rows = read_log(record.run_dir / "log.csv")
    train_rows = [r for r in rows if r["critic1_loss"]]
    assert len(train_rows) >= 3
    for name in (
        "alpha",
        "entropy",
        "q_mean",
        "critic1_loss",
        "critic2_loss",
        "actor_loss",
        "steps_per_sec",
    ):
        assert all(np.isfinite(float(r[name])) for r in train_rows), name
    assert float(train_rows[-1]["alpha"]) != pytest.approx(1.0)
    assert (record.run_dir / "checkpoints" / "final.pt").exists()
    assert record.run_dir == tmp_path / "run"


def test_stop_return_ends_the_run_at_the_first_good_evaluation(tmp_path):
    record = sac.train(tiny(tmp_path, stop_return=-1e9))
    assert record.steps == 100 and record.eval_steps == [100]
    assert (record.run_dir / "checkpoints" / "final.pt").exists()
    with pytest.raises(RLTeachError, match="stop_return"):
        tiny(tmp_path, stop_return=math.nan).validate()


def test_resume_continues_exactly(tmp_path):
    common = dict(
        total_steps=400,
        checkpoint_every=150,
        save_replay=True,
        alpha="auto",
        n_step=2,
        noisy=True,
    )
    full = sac.train(tiny(tmp_path / "a", **common))
    part = tiny(tmp_path / "b", **common)
    stopped = sac.train(part, stop_at=200)
    assert stopped.steps == 200
    assert not (stopped.run_dir / "checkpoints" / "final.pt").exists()
    resumed = sac.train(part, resume=True)
    assert resumed.steps == 400
    for name in ("policy", "critic", "critic_target"):
        a = getattr(full.agent, name).state_dict()
        b = getattr(resumed.agent, name).state_dict()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert full.agent.alpha.item() == resumed.agent.alpha.item()
    assert full.eval_means == resumed.eval_means
    rows_a = read_log(full.run_dir / "log.csv")
    rows_b = read_log(resumed.run_dir / "log.csv")
    keys = ("step", "episode_return", "critic1_loss", "alpha", "eval_mean")
    assert [[r[k] for k in keys] for r in rows_a] == [
        [r[k] for k in keys] for r in rows_b
    ]


def test_resume_with_other_config_is_refused(tmp_path):
    cfg = tiny(tmp_path, total_steps=200)
    sac.train(cfg)
    with pytest.raises(RLTeachError, match="different config"):
        sac.train(dataclasses.replace(cfg, lr=0.5), resume=True)


def test_load_agent_round_trip(tmp_path):
    record = sac.train(tiny(tmp_path, total_steps=200))
    agent = load_agent(record.run_dir)
    assert isinstance(agent, sac.SACAgent)
    obs = np.array([0.2, 0.1, -0.4], np.float32)
    np.testing.assert_array_equal(
        agent.act(obs, explore=False), record.agent.act(obs, explore=False)
    )
    ckpt = torch.load(
        record.run_dir / "checkpoints" / "final.pt", weights_only=True
    )
    ckpt["config"]["hidden"] = (64, 64)
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(RLTeachError, match="does not match"):
        load_agent(tmp_path / "bad.pt")


def test_cli_trains_with_learned_alpha(tmp_path, capsys):
    from rlteach.cli import main

    run_dir = tmp_path / "cli"
    code = main(
        [
            "train",
            "sac",
            "--preset",
            "pendulum",
            "--alpha",
            "auto",
            "--total-steps",
            "120",
            "--learning-starts",
            "60",
            "--batch-size",
            "8",
            "--hidden",
            "16",
            "16",
            "--max-episode-steps",
            "40",
            "--eval-episodes",
            "1",
            "--no-progress",
            "--threads",
            "1",
            "--run-dir",
            str(run_dir),
        ]
    )
    assert code == 0
    assert "run folder" in capsys.readouterr().out
    assert load_agent(run_dir).cfg.alpha == "auto"


HOPPER_OPTIONS = [
    dict(alpha=0.2, target_update="soft", noisy=False, n_step=1),
    dict(alpha="auto", target_update="hard", noisy=True, n_step=3),
    dict(alpha="auto", target_update="soft", noisy=True, n_step=1),
    dict(alpha=0.2, target_update="hard", noisy=False, n_step=3),
]


@pytest.mark.parametrize(
    "options",
    HOPPER_OPTIONS,
    ids=lambda o: "-".join(f"{k}={v}" for k, v in o.items()),
)
def test_hopper_short_run_with_every_option(tmp_path, options):
    cfg = sac.make_config(
        "seed",
        env_id="Hopper-v5",
        total_steps=300,
        learning_starts=200,
        batch_size=32,
        buffer_size=1_000,
        hidden=(64, 64),
        target_update_every=20,
        eval_every_episodes=100,
        eval_episodes=1,
        progress=False,
        threads=1,
        run_dir=str(tmp_path / "hopper"),
        **options,
    )
    record = sac.train(cfg)
    assert record.steps == 300
    assert record.agent.gradient_steps == 100
    assert record.agent.act_dim == 3 and record.agent.obs_dim == 11
    assert np.isfinite(record.last_eval)
    rows = [r for r in read_log(record.run_dir / "log.csv") if r["alpha"]]
    assert rows and all(np.isfinite(float(r["critic2_loss"])) for r in rows)
