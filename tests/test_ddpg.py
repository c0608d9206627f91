"""DDPG and TD3: configs, presets, the three TD3 fixes, checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rlteach import RLTeachError
from rlteach.agents import ddpg, load_agent
from rlteach.nets.critics import QCritic, TwinQ
from rlteach.training.run import read_log
from tests import continuous
from tests.continuous import filled_replay, params


def tiny(tmp_path, **overrides):
    return continuous.tiny(ddpg, tmp_path, **overrides)


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# -- configs ------------------------------------------------------------


def test_presets():
    cfg = ddpg.make_config("seed")
    assert cfg.algo == "ddpg" and cfg.lr == 3e-4 and cfg.batch_size == 32
    assert cfg.buffer_size == 1_000_000 and cfg.tau == 0.005
    assert cfg.learning_starts == 10_000 and cfg.hidden == (256, 256)
    assert ddpg.make_config("standard").batch_size == 256
    td3 = ddpg.make_config("pendulum", algo="td3")
    assert td3.algo == "td3" and td3.env_id == "Pendulum-v1"
    assert td3.policy_delay == 2 and td3.policy_noise == 0.2
    assert td3.noise_clip == 0.5
    for name in ddpg.DDPG_PRESETS:
        ddpg.make_config(name).validate()


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(algo="ppo"), "algo"),
        (dict(tau=0.0), "tau"),
        (dict(tau=2.0), "tau"),
        (dict(exploration_noise=-0.1), "exploration_noise"),
        (dict(policy_noise=-1.0), "policy_noise"),
        (dict(noise_clip=-1.0), "noise_clip"),
        (dict(policy_delay=0), "policy_delay"),
        (dict(target_update="never"), "target_update"),
        (dict(n_step=0), "n_step"),
        (dict(batch_size=64, buffer_size=32), "batch_size"),
    ],
)
def test_bad_config_names_the_field(overrides, field):
    with pytest.raises(RLTeachError, match=field):
        ddpg.make_config("seed", **overrides).validate()


def test_unknown_preset_and_field():
    with pytest.raises(RLTeachError, match="preset"):
        ddpg.make_config("ant-fast")
    with pytest.raises(RLTeachError, match="alpha"):
        ddpg.make_config("seed", alpha=0.2)


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_refuses_discrete_actions(tmp_path, algo):
    with pytest.raises(RLTeachError, match=algo.upper()):
        ddpg.train(tiny(tmp_path, env_id="CartPole-v1", algo=algo))


# -- the agent ----------------------------------------------------------


def test_ddpg_has_one_critic_td3_two():
    cfg = ddpg.make_config("seed", hidden=(16,))
    agent = ddpg.DDPGAgent(cfg, 3, 1)
    assert isinstance(agent.critic, QCritic)
    assert agent.metric_names == ["critic_loss", "actor_loss", "q_mean"]
    td3 = ddpg.DDPGAgent(dataclasses.replace(cfg, algo="td3"), 3, 1)
    assert isinstance(td3.critic, TwinQ)
    assert td3.metric_names[:2] == ["critic1_loss", "critic2_loss"]


def test_ddpg_updates_actor_and_targets_every_step(tmp_path):
    cfg = tiny(tmp_path)
    torch.manual_seed(0)
    agent = ddpg.DDPGAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    actor0, target0 = params(agent.actor), params(agent.actor_target)
    metrics = agent.update(replay.sample(cfg.batch_size))
    assert metrics.shape == (3,) and torch.isfinite(metrics).all()
    assert not same(actor0, params(agent.actor))
    for old_t, new_a, new_t in zip(
        target0, params(agent.actor), params(agent.actor_target), strict=True
    ):
        torch.testing.assert_close(
            new_t, (1 - cfg.tau) * old_t + cfg.tau * new_a
        )


def test_td3_delays_actor_and_target_updates(tmp_path):
    cfg = tiny(tmp_path, algo="td3", policy_delay=3)
    torch.manual_seed(0)
    agent = ddpg.DDPGAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    actor0 = params(agent.actor)
    targets0 = params(agent.actor_target) + params(agent.critic_target)
    critic0 = params(agent.critic)
    for _ in range(2):
        agent.update(replay.sample(cfg.batch_size))
        assert same(actor0, params(agent.actor))
        assert same(
            targets0, params(agent.actor_target) + params(agent.critic_target)
        )
    assert not same(critic0, params(agent.critic))
    agent.update(replay.sample(cfg.batch_size))
    assert not same(actor0, params(agent.actor))
    assert not same(
        targets0, params(agent.actor_target) + params(agent.critic_target)
    )


def test_td3_target_uses_smoothing_and_the_smaller_critic(tmp_path):
    # With zero smoothing noise the critic target is exactly the clipped
    # double-Q target at the target actor's action.
    cfg = tiny(tmp_path, algo="td3", policy_noise=0.0)
    torch.manual_seed(0)
    agent = ddpg.DDPGAgent(cfg, 3, 1)
    batch = filled_replay(cfg).sample(cfg.batch_size)
    with torch.no_grad():
        a = agent.actor_target(batch.next_obs)
        q1, q2 = agent.critic_target(batch.next_obs, a)
        y = batch.reward + batch.discount * torch.minimum(q1, q2)
        q_now1, _ = agent.critic(batch.obs, batch.action)
    expected = ((q_now1 - y) ** 2).mean()
    metrics = agent.update(batch)
    torch.testing.assert_close(metrics[0], expected)


def test_exploration_noise_and_bounds():
    cfg = ddpg.make_config("seed", hidden=(16,), exploration_noise=0.5)
    torch.manual_seed(0)
    agent = ddpg.DDPGAgent(cfg, 3, 1, [-2.0], [2.0])
    obs = np.zeros(3, np.float32)
    greedy = agent.act(obs, explore=False)
    noisy = np.array([agent.act(obs, explore=True) for _ in range(50)])
    assert np.all(np.abs(noisy) <= 2) and noisy.std() > 0.1
    np.testing.assert_array_equal(greedy, agent.act(obs, explore=False))
    np.testing.assert_allclose(
        greedy, 2 * agent.policy_action(obs, explore=False), rtol=1e-6
    )


def test_hard_target_update(tmp_path):
    cfg = tiny(tmp_path, target_update="hard", target_update_every=2)
    torch.manual_seed(0)
    agent = ddpg.DDPGAgent(cfg, 3, 1)
    replay = filled_replay(cfg)
    target0 = params(agent.critic_target)
    agent.update(replay.sample(cfg.batch_size))
    assert same(target0, params(agent.critic_target))
    agent.update(replay.sample(cfg.batch_size))
    assert same(params(agent.critic), params(agent.critic_target))
    assert same(params(agent.actor), params(agent.actor_target))


# -- training runs --------------------------------------------------------


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_tiny_run_and_load_agent(tmp_path, algo):
    record = ddpg.train(tiny(tmp_path, algo=algo, n_step=2, noisy=True))
    assert record.algo == algo and record.steps == 300
    assert record.eval_steps == [100, 200, 300]
    assert record.run_dir == tmp_path / "run"
    rows = [r for r in read_log(record.run_dir / "log.csv") if r["q_mean"]]
    assert rows and all(np.isfinite(float(r["actor_loss"])) for r in rows)
    agent = load_agent(record.run_dir)
    assert isinstance(agent, ddpg.DDPGAgent) and agent.cfg.algo == algo
    obs = np.array([0.3, -0.2, 0.1], np.float32)
    np.testing.assert_array_equal(
        agent.act(obs, explore=False), record.agent.act(obs, explore=False)
    )


def test_default_run_dir_names_the_algo():
    cfg = ddpg.make_config("seed", algo="td3", env_id="Ant-v5", seed=3)
    assert str(cfg.default_run_dir()) == "runs/td3-Ant-v5-s3"


def test_td3_resume_continues_exactly(tmp_path):
    common = dict(
        algo="td3", total_steps=400, checkpoint_every=150, save_replay=True
    )
    full = ddpg.train(tiny(tmp_path / "a", **common))
    part = tiny(tmp_path / "b", **common)
    assert ddpg.train(part, stop_at=200).steps == 200
    resumed = ddpg.train(part, resume=True)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        a = getattr(full.agent, name).state_dict()
        b = getattr(resumed.agent, name).state_dict()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert full.eval_means == resumed.eval_means


def test_sac_checkpoint_is_not_a_ddpg_one(tmp_path):
    from rlteach.agents import sac as sac_module

    cfg = sac_module.make_config(
        "pendulum",
        total_steps=100,
        learning_starts=50,
        batch_size=8,
        hidden=(8,),
        max_episode_steps=50,
        eval_episodes=1,
        progress=False,
        run_dir=str(tmp_path / "sac"),
    )
    record = sac_module.train(cfg)
    with pytest.raises(RLTeachError, match="not ddpg or td3"):
        ddpg.load(record.run_dir)


def test_cli_trains_td3(tmp_path, capsys):
    from rlteach.cli import main

    run_dir = tmp_path / "cli"
    args = (
        "train td3 --preset pendulum --total-steps 120 --learning-starts 60"
        " --batch-size 8 --hidden 16 16 --max-episode-steps 40"
        " --eval-episodes 1 --no-progress --threads 1 --run-dir"
    ).split()
    assert main([*args, str(run_dir)]) == 0
    assert "run folder" in capsys.readouterr().out
    agent = load_agent(run_dir)
    assert agent.cfg.algo == "td3" and agent.cfg.hidden == (16, 16)


def test_weights_only_checkpoint_keeps_actor_and_critic(tmp_path):
    from rlteach.training.checkpoint import (
        load_checkpoint,
        save_checkpoint,
        weights_only,
    )

    record = ddpg.train(tiny(tmp_path, algo="td3"))
    ckpt = load_checkpoint(record.run_dir / "checkpoints" / "final.pt")
    path = save_checkpoint(tmp_path / "weights.pt", weights_only(ckpt))
    agent = ddpg.load(path)
    obs = torch.randn(8, 3)  # Pendulum
    with torch.no_grad():
        np.testing.assert_array_equal(
            agent.actor(obs).numpy(), record.agent.actor(obs).numpy()
        )
        target = agent.actor_target(obs)
    assert torch.equal(target, agent.actor(obs).detach())
