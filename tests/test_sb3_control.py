"""The same-settings control: Stable-Baselines3's SAC trained from an
rlteach config, written as an rlteach run folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rlteach import results
from rlteach.agents import load_agent, sb3_sac
from rlteach.envs import make_env
from rlteach.errors import RLTeachError
from rlteach.training.evaluate import evaluate_episodes
from rlteach.training.seeding import seed_streams


def tiny(run_dir, **overrides):
    # Pendulum's episodes are 200 steps and its torque is in [-2, 2], so
    # the actions are rescaled on the way to the env
    fields = dict(
        env_id="Pendulum-v1",
        total_steps=600,
        learning_starts=200,
        buffer_size=1_000,
        eval_every_episodes=1,
        eval_episodes=1,
        seed=0,
        run_dir=str(run_dir),
        threads=1,
        progress=False,
    )
    return sb3_sac.make_config("seed", **{**fields, **overrides})


@pytest.fixture(scope="module")
def control(tmp_path_factory):
    cfg = tiny(tmp_path_factory.mktemp("sb3") / "run", alpha="auto")
    return cfg, sb3_sac.train(cfg)


def test_the_control_writes_an_rlteach_run_folder(control):
    cfg, record = control
    assert record.steps == 600 and record.episodes == 3
    # the seed's protocol: an evaluation every `eval_every_episodes`
    assert record.eval_steps == [200, 400, 600]
    summary = results.summary(record.run_dir)
    assert summary["state"] == "complete" and summary["budget"] == 600
    assert summary["final_return"] == pytest.approx(record.eval_means[-1])
    config = json.loads((record.run_dir / "config.json").read_text())
    assert config["implementation"].startswith("sb3 ")
    assert config["batch_size"] == 32 and config["alpha"] == "auto"
    rows = [
        r
        for r in (record.run_dir / "log.csv").read_text().splitlines()[1:]
        if r.split(",")[2]  # training episodes
    ]
    alphas = [float(r.split(",")[-1]) for r in rows]
    # the learned temperature starts at alpha_init and moves once updates
    # begin (after learning_starts)
    assert len(rows) == 3 and alphas[0] == pytest.approx(1.0, abs=0.05)
    assert alphas[-1] < alphas[0]
    assert record.agent.batch_size == 32
    assert record.agent.learning_starts == 200


def test_the_saved_actor_acts_as_sb3s_and_scores_its_evaluation(control):
    cfg, record = control
    agent = load_agent(record.run_dir)
    model = record.agent
    rng = np.random.default_rng(0)
    for obs in rng.normal(size=(20, 3)).astype(np.float32):
        ours = agent.act(obs, explore=False)
        theirs = model.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(ours, theirs, atol=1e-5)
    seed = seed_streams(cfg.seed).eval_seed
    env = make_env(cfg.env_id, seed=seed, for_eval=True)
    again = evaluate_episodes(
        env, lambda o: agent.act(o, explore=False), 1, seed=seed
    )
    env.close()
    assert again.mean == pytest.approx(record.eval_means[-1], rel=1e-4)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(noisy=True), "no noisy=True"),
        (dict(n_step=3), "no n_step=3"),
        (dict(target_update="hard"), "no target_update='hard'"),
        (dict(batch_size=0), "batch_size"),
    ],
)
def test_settings_sb3_cannot_match_are_refused(tmp_path, overrides, message):
    with pytest.raises(RLTeachError, match=message):
        sb3_sac.train(tiny(tmp_path / "run", **overrides))
    assert not (tmp_path / "run").exists()  # nothing written


def test_a_control_run_does_not_resume(tmp_path):
    with pytest.raises(RLTeachError, match="cannot resume"):
        sb3_sac.train(tiny(tmp_path / "run"), resume=True)


def test_the_cli_trains_the_control_and_refuses_what_it_lacks(
    tmp_path, capsys
):
    from rlteach import cli

    run = tmp_path / "run"
    argv = ["train", "sb3-sac", "--env", "Pendulum-v1", "--run-dir", str(run)]
    assert cli.main(argv + ["--seeds", "0,1"]) == 2
    assert "one seed per process" in capsys.readouterr().err
    assert cli.main(argv + ["--noisy"]) == 2
    err = capsys.readouterr().err
    assert "no noisy=True" in err and "Traceback" not in err
    assert not run.exists()
    tiny_flags = [
        "--total-steps", "400", "--learning-starts", "200",
        "--buffer-size", "1000", "--eval-every-episodes", "1",
        "--eval-episodes", "1", "--no-progress", "--threads", "1",
    ]  # fmt: skip
    assert cli.main(argv + tiny_flags) == 0
    assert "run folder:" in capsys.readouterr().out
    assert results.summary(run)["state"] == "complete"
