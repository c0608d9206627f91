"""Many-seed training runs: folders, resume, divergence, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rlteach import cli
from rlteach.agents import batched_offpolicy as bo
from rlteach.agents import ddpg, load_agent, sac
from rlteach.training.checkpoint import load_checkpoint
from rlteach.training.run import read_log

TINY = dict(
    total_steps=240,
    learning_starts=60,
    batch_size=16,
    buffer_size=1_000,
    hidden=(16, 16),
    max_episode_steps=50,
    eval_every_episodes=2,
    eval_episodes=1,
    checkpoint_every=1_000,
    save_replay=True,
    progress=False,
)


def tiny_sac(tmp_path, name="run", **overrides):
    values = dict(TINY, run_dir=str(tmp_path / name))
    values.update(overrides)
    return sac.make_config("pendulum", **values)


def test_two_seeds_write_two_ordinary_run_folders(tmp_path):
    result = sac.train(tiny_sac(tmp_path), seeds=[0, 1])
    assert isinstance(result, bo.SeedRuns) and len(result) == 2
    assert not result.diverged
    for seed, record in zip([0, 1], result, strict=True):
        assert record.run_dir == tmp_path / f"run-s{seed}"
        config = json.loads((record.run_dir / "config.json").read_text())
        assert config["seed"] == seed
        assert record.steps == 240 and record.episodes == 240 // 50
        rows = read_log(record.run_dir / "log.csv")
        assert any(r.get("critic1_loss") not in (None, "") for r in rows)
        agent = load_agent(record.run_dir)
        assert isinstance(agent, sac.SACAgent)
        # the loaded final weights are the trained learner's
        torch.testing.assert_close(
            agent.policy.state_dict(), record.agent.policy.state_dict()
        )
    a, b = (load_agent(r.run_dir) for r in result)
    assert not torch.equal(a.policy.net[0].weight, b.policy.net[0].weight), (
        "the two seeds trained the same network"
    )
    assert "seed 0" in result.message() and "seed 1" in result.message()


def run_logs(result):
    return [(r.run_dir / "log.csv").read_text() for r in result]


def final_params(result):
    return [load_checkpoint(r.run_dir / "checkpoints/final.pt")["agent"]
            for r in result]  # fmt: skip


def wall_times(result, name):
    """(wall_seconds, pieces) of each seed's checkpoint ``name``."""
    ckpts = [load_checkpoint(r.run_dir / "checkpoints" / name) for r in result]
    return [(c["wall_seconds"], c["pieces"]) for c in ckpts]


def assert_states_equal(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_states_equal(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, list | tuple):
        for u, v in zip(a, b, strict=True):
            assert_states_equal(u, v)
    else:
        assert a == b


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_killed_and_resumed_batched_run_is_bitwise_the_same(tmp_path, algo):
    def cfg(name):
        if algo == "sac":
            return tiny_sac(tmp_path, name, alpha="auto")
        values = dict(TINY, run_dir=str(tmp_path / name), algo="td3")
        return ddpg.make_config("pendulum", **values)

    train = sac.train if algo == "sac" else ddpg.train
    whole = train(cfg("whole"), seeds=[0, 2])
    # stop mid-episode (not a multiple of the 50-step episodes)
    part = train(cfg("split"), seeds=[0, 2], stop_at=137)
    assert [r.steps for r in part] == [137, 137]
    assert not (part[0].run_dir / "checkpoints/final.pt").exists()
    resumed = train(cfg("split"), seeds=[0, 2], resume=True)
    assert [r.steps for r in resumed] == [240, 240]
    assert [p for _, p in wall_times(resumed, "final.pt")] == [2, 2]
    assert run_logs_without_speed(whole) == run_logs_without_speed(resumed)
    for a, b in zip(final_params(whole), final_params(resumed), strict=True):
        assert_states_equal(a, b)


def test_batched_resume_ignores_what_does_not_change_the_run(tmp_path):
    """The folder's spelling, the checkpoint interval and a raised budget
    may differ on resume; a
    setting that changes the run is refused, naming the field, as a
    single-seed resume does."""
    train = sac.train
    train(tiny_sac(tmp_path, "r"), seeds=[0, 1], stop_at=100)
    with pytest.raises(Exception) as info:
        train(tiny_sac(tmp_path, "r", batch_size=8), seeds=[0, 1],
              resume=True)  # fmt: skip
    message = str(info.value)
    assert "batch_size (16 in the checkpoint, 8 now)" in message
    respelled = tiny_sac(tmp_path, "./r", checkpoint_every=500,
                         total_steps=300)  # fmt: skip
    resumed = train(respelled, seeds=[0, 1], resume=True)
    assert [r.steps for r in resumed] == [300, 300]
    whole = train(tiny_sac(tmp_path, "whole", total_steps=300), seeds=[0, 1])
    assert run_logs_without_speed(resumed) == run_logs_without_speed(whole)


def run_logs_without_speed(result):
    out = []
    for r in result:
        rows = read_log(r.run_dir / "log.csv")
        out.append([{k: v for k, v in row.items() if k != "steps_per_sec"}
                    for row in rows])  # fmt: skip
    return out


class PoisonSeed(bo.BatchedSAC):
    """Seed index 1's critic turns non-finite at its 20th update."""

    def update(self, batches):
        metrics = super().update(batches)
        if self.agents[0].gradient_steps == 20:
            with torch.no_grad():
                next(iter(self.critic.params.values()))[1].fill_(np.nan)
        return metrics


def test_a_diverged_seed_stops_and_the_others_go_on(tmp_path, monkeypatch):
    monkeypatch.setattr(bo, "BatchedSAC", PoisonSeed)
    result = sac.train(tiny_sac(tmp_path), seeds=[4, 5, 6])
    assert list(result.diverged) == [5]
    stopped = result.diverged[5]
    assert 60 < stopped < 240
    assert result[1].steps == stopped
    assert not (result[1].run_dir / "checkpoints/final.pt").exists()
    for r in (result[0], result[2]):
        assert r.steps == 240
        assert (r.run_dir / "checkpoints/final.pt").exists()
        rows = read_log(r.run_dir / "log.csv")
        losses = [float(x["critic1_loss"]) for x in rows
                  if x.get("critic1_loss") not in (None, "")]  # fmt: skip
        assert losses and np.all(np.isfinite(losses))
    message = result.message()
    assert f"seed 5 (step {stopped})" in message
    # the single-seed divergence message: the step, the quantity, the cause
    why = result.reasons[5]
    assert f"training diverged at step {stopped}" in why
    assert "critic loss" in why and "learning rate" in why
    assert list(result.reasons) == [5] and why in message


def test_cli_trains_two_seeds_then_eval_and_plot_read_them(tmp_path, capsys):
    run = tmp_path / "cli"
    argv = ["train", "sac", "--preset", "pendulum", "--seeds", "0,1",
            "--total-steps", "150", "--learning-starts", "60",
            "--batch-size", "16", "--hidden", "16", "16",
            "--max-episode-steps", "50", "--eval-episodes", "1",
            "--no-progress", "--run-dir", str(run)]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "seed 0" in out and "seed 1" in out
    folders = [tmp_path / "cli-s0", tmp_path / "cli-s1"]
    for folder in folders:
        assert cli.main(["eval", str(folder), "--episodes", "1"]) == 0
    assert "mean return" in capsys.readouterr().out
    png = tmp_path / "curve.png"
    assert cli.main(["plot", *map(str, folders), "--out", str(png)]) == 0
    assert png.stat().st_size > 0


@pytest.mark.parametrize(
    "seeds, message",
    [("", "empty"), ("1,1", "repeat 1"), ("-3", "negative"),
     ("2-0", "backwards"), ("x", "malformed")],
)  # fmt: skip
def test_cli_refuses_bad_seed_lists(seeds, message, capsys):
    assert cli.main(["train", "sac", "--seeds", seeds]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def tiny_dqn(tmp_path, name="dqn", **overrides):
    from rlteach.agents import dqn

    values = dict(
        total_steps=300, learning_starts=60, batch_size=16,
        buffer_size=1_000, hidden=16, mlp_torso=(16,), n_atoms=11,
        eval_every=150, eval_episodes=1, target_update_every=40,
        checkpoint_every=1_000, save_replay=True, progress=False,
        run_dir=str(tmp_path / name),
    )  # fmt: skip
    values.update(overrides)
    return dqn.make_config("cartpole", **values)


def test_dqn_rainbow_seeds_resume_bitwise(tmp_path):
    """Rainbow (PER priorities per seed, noisy nets, C51, n-step) over
    two seeds, killed mid-episode and resumed, equals the whole run."""
    from rlteach.agents import dqn

    flags = dict(dqn.VARIANTS["rainbow"])
    whole = dqn.train(tiny_dqn(tmp_path, "whole", **flags), seeds=[1, 2])
    assert [r.steps for r in whole] == [300, 300]
    assert [r.eval_steps for r in whole] == [[150, 300], [150, 300]]
    part = dqn.train(
        tiny_dqn(tmp_path, "split", **flags), seeds=[1, 2], stop_at=173
    )
    assert [r.steps for r in part] == [173, 173]
    part_wall = wall_times(part, "last.pt")
    resumed = dqn.train(
        tiny_dqn(tmp_path, "split", **flags), seeds=[1, 2], resume=True
    )
    assert run_logs_without_speed(whole) == run_logs_without_speed(resumed)
    # every seed's checkpoint carries the process's wall time, both pieces
    assert [p for _, p in part_wall] == [1, 1]
    resumed_wall = wall_times(resumed, "final.pt")
    assert [p for _, p in resumed_wall] == [2, 2]
    assert resumed_wall[0][0] > part_wall[0][0] > 0
    for a, b in zip(final_params(whole), final_params(resumed), strict=True):
        assert_states_equal(a, b)
    a, b = (load_agent(r.run_dir) for r in whole)
    assert isinstance(a, dqn.DQNAgent)
    assert not torch.equal(
        next(a.q_net.parameters()), next(b.q_net.parameters())
    )


def test_dqn_a_diverged_seed_stops_with_the_single_seed_message(
    tmp_path, monkeypatch
):
    """Seed index 0's Q-network turns non-finite at its 30th update: that
    seed stops, named with the quantity; the other runs to the end."""
    from rlteach.agents import batched_dqn

    class Poison(batched_dqn.BatchedDQN):
        calls = 0

        def update(self, batches):
            Poison.calls += 1
            if Poison.calls == 30:
                with torch.no_grad():
                    for p in self.agents[0].q_net.parameters():
                        p.fill_(np.inf)
            return super().update(batches)

    monkeypatch.setattr(batched_dqn, "BatchedDQN", Poison)
    from rlteach.agents import dqn

    result = dqn.train(tiny_dqn(tmp_path), seeds=[3, 4])
    assert list(result.diverged) == [3]
    stopped = result.diverged[3]
    assert 60 < stopped < 300
    assert result[0].steps == stopped and result[1].steps == 300
    why = result.reasons[3]
    assert f"training diverged at step {stopped}" in why
    assert "Q-network loss" in why or "the Q is" in why
    assert not (result[0].run_dir / "checkpoints/final.pt").exists()
    assert (result[1].run_dir / "checkpoints/final.pt").exists()


def test_cli_dqn_seeds_range(tmp_path, capsys):
    run = tmp_path / "c"
    argv = [
        "train",
        "dqn",
        "--preset",
        "cartpole",
        "--seeds",
        "0-1",
        "--total-steps",
        "120",
        "--learning-starts",
        "50",
        "--batch-size",
        "8",
        "--eval-every",
        "120",
        "--eval-episodes",
        "1",
        "--no-progress",
        "--run-dir",
        str(run),
    ]
    # fmt: skip
    assert cli.main(argv) == 0
    assert "seed 1" in capsys.readouterr().out
    for seed in (0, 1):
        folder = tmp_path / f"c-s{seed}"
        config = json.loads((folder / "config.json").read_text())
        assert config["seed"] == seed
        assert cli.main(["eval", str(folder), "--episodes", "1"]) == 0


def test_seeds_benchmark_clocks_the_batched_loops():
    """The benchmark's cases run the batched loops and clock seed 0's
    env (timings are not asserted: they depend on the machine's load)."""
    from benchmarks import bench_seeds

    sizes = bench_seeds.SIZES["tiny"]
    for rate in (
        bench_seeds.sac_case(sizes["sac"], 2, 1),
        bench_seeds.dqn_case("cartpole", sizes["cartpole"], 2, 1),
        bench_seeds.dqn_case("cartpole", sizes["cartpole"], 0, 1),
    ):
        assert rate["wall"] > 0 and rate["cpu"] > 0
