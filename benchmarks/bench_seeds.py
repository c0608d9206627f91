"""Benchmark 8: K seeds in one process, aggregate env steps/s.

``train(cfg, seeds=[...])`` trains K learners as one batched computation
(:mod:`rlteach.agents.batched_offpolicy`, :mod:`rlteach.agents.
batched_dqn`). This benchmark clocks short runs of it at K = 1, 2, 4, 8
(Pong: 1, 2, 4), one process, one torch thread, all cases alternating in
one run, and reports the env steps per second summed over the K seeds,
against the ordinary single-seed ``train`` (K=1) and against SB3's
single-seed agent:

- SAC seed preset on Hopper-v5;
- DQN cartpole preset on CartPole-v1;
- DQN Pong preset (Nature DQN; a 20k-frame replay per seed, since only
  speed is measured).

The step clock sits in seed 0's training env: one loop iteration steps
every seed's env once and takes every seed's gradient step, so K steps
per iteration.

Usage: ``python -m benchmarks.bench_seeds [--quick] [--repeats N]``
"""

from __future__ import annotations

import dataclasses
import time
import warnings

from benchmarks import common, loops
from benchmarks.cli import standalone

NAME = "seeds"
SIZES = {
    "tiny": dict(
        sac=loops.LoopSize(learning_starts=64, warmup=2, steps=8),
        cartpole=loops.LoopSize(learning_starts=100, warmup=4, steps=20),
        pong=loops.LoopSize(learning_starts=40, warmup=2, steps=4),
    ),
    "quick": dict(
        sac=loops.LoopSize(learning_starts=300, warmup=30, steps=150),
        cartpole=loops.LoopSize(learning_starts=1000, warmup=100, steps=600),
        pong=loops.LoopSize(learning_starts=200, warmup=5, steps=30),
    ),
    "full": dict(
        sac=loops.LoopSize(learning_starts=1000, warmup=100, steps=600),
        cartpole=loops.LoopSize(learning_starts=1000, warmup=200, steps=2000),
        pong=loops.LoopSize(learning_starts=500, warmup=10, steps=100),
    ),
}
KS = {"sac": (1, 2, 4, 8), "cartpole": (1, 2, 4, 8), "pong": (1, 2, 4)}
REPEATS = {"tiny": 1, "quick": 1, "full": 2}
TARGETS = {  # (task, K): wanted aggregate speed-up over single-seed K=1
    ("sac", 4): 2.2,
    ("sac", 8): 3.0,
    ("cartpole", 8): 3.0,
}
SAC_VS_SB3_K8 = 5.0
PONG_BUFFER = 20_000


def _seeds(k: int) -> list[int] | None:
    return None if k == 0 else list(range(k))


def sac_case(size: loops.LoopSize, k: int, threads: int) -> dict:
    """k = 0: the single-seed ``train``; k >= 1: ``train(seeds=0..k-1)``."""
    from rlteach.agents import sac

    with common.scratch_dir() as tmp:
        cfg = loops.sac_config(size, 0, threads, str(tmp / "run"))
        with common.clocked_training_env(sac) as clocks:
            sac.train(cfg, seeds=_seeds(k))
    return _aggregate(clocks[0], size, max(k, 1))


def dqn_cfg(task: str, size: loops.LoopSize, threads: int, run_dir: str):
    from rlteach.agents import dqn

    if task == "pong":
        cfg = loops.dqn_config(size, "nature", 0, threads, run_dir)
        return dataclasses.replace(cfg, buffer_size=PONG_BUFFER)
    return dqn.make_config(
        "cartpole",
        total_steps=size.total,
        learning_starts=size.learning_starts,
        eval_episodes=0,
        checkpoint_every=10**9,
        progress=False,
        threads=threads,
        run_dir=run_dir,
    )


def dqn_case(task: str, size: loops.LoopSize, k: int, threads: int) -> dict:
    from rlteach.agents import batched_dqn, dqn

    module = dqn if k == 0 else batched_dqn
    with common.scratch_dir() as tmp:
        cfg = dqn_cfg(task, size, threads, str(tmp / "run"))
        with common.clocked_training_env(module) as clocks:
            dqn.train(cfg, seeds=_seeds(k))
    return _aggregate(clocks[0], size, max(k, 1))


def sb3_cartpole(size: loops.LoopSize, threads: int) -> dict:
    """SB3's DQN with the cartpole preset's values."""
    loops.require_sb3()
    from stable_baselines3 import DQN

    from rlteach.envs import make_env

    common.set_threads(threads)
    with common.scratch_dir() as tmp:
        cfg = dqn_cfg("cartpole", size, threads, str(tmp))
    env = common.step_clock_env(make_env(cfg.env_id, seed=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DQN(
            "MlpPolicy",
            env,
            learning_rate=cfg.lr,
            buffer_size=cfg.buffer_size,
            learning_starts=cfg.learning_starts,
            batch_size=cfg.batch_size,
            tau=1.0,
            gamma=cfg.gamma,
            train_freq=cfg.train_freq,
            gradient_steps=1,
            target_update_interval=cfg.target_update_every,
            exploration_fraction=cfg.eps_decay_steps / cfg.total_steps,
            exploration_final_eps=cfg.eps_final,
            max_grad_norm=cfg.max_grad_norm,
            policy_kwargs=dict(net_arch=[*cfg.mlp_torso, cfg.hidden]),
            seed=0,
            device="cpu",
            verbose=0,
        )
        model.learn(total_timesteps=size.total)
    env.close()
    return common.loop_rate(env, size.start, size.steps)


def _aggregate(clock, size: loops.LoopSize, k: int) -> dict:
    rate = common.loop_rate(clock, size.start, size.steps)
    # one iteration = k env steps: seconds per (summed) env step
    return {"wall": rate["wall"] / k, "cpu": rate["cpu"] / k}


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    sizes = SIZES[size]
    repeats = repeats or REPEATS[size]
    load0, t0 = common.load_average(), time.perf_counter()
    common.set_threads(threads)
    cases = {}
    for task, ks in KS.items():
        for k in (0, *ks):
            if task == "sac":
                fn = lambda k=k: sac_case(sizes["sac"], k, threads)  # noqa: E731
            else:
                fn = lambda t=task, k=k: dqn_case(t, sizes[t], k, threads)  # noqa: E731
            cases[(task, k)] = fn
    cases[("sac", "sb3")] = lambda: loops.sb3_sac(sizes["sac"], 0, threads)
    cases[("cartpole", "sb3")] = lambda: sb3_cartpole(
        sizes["cartpole"], threads
    )
    cases[("pong", "sb3")] = lambda: loops.sb3_dqn(
        dataclasses.replace(sizes["pong"]), "nature", 0, threads
    )
    samples = common.alternate(cases, rounds=repeats, warmup=0)

    rows, targets = [], {}
    for task, ks in KS.items():
        single = samples[(task, 0)]
        sb3 = samples[(task, "sb3")]
        for k in ("sb3", 0, *ks):
            s = samples[(task, k)]
            label = {"sb3": "SB3 single seed", 0: "single-seed train"}.get(
                k, f"K={k} batched"
            )
            row = {
                "task": task,
                "case": label,
                "k": 1 if k in ("sb3", 0) else k,
                "steps_per_s": 1.0 / common.median(s, "wall"),
                "cpu_ms_per_step": 1e3 * common.median(s, "cpu"),
                "vs_single": common.paired_ratio(single, s, "wall"),
                "vs_sb3": common.paired_ratio(sb3, s, "wall"),
                "samples": s,
            }
            rows.append(row)
            if (task, k) in TARGETS:
                want = TARGETS[(task, k)]
                targets[f"{task}_k{k}_vs_k1"] = {
                    "target": f">= {want}x single-seed steps/s",
                    "measured": row["vs_single"],
                    "met": row["vs_single"] >= want,
                }
            if (task, k) == ("sac", 8):
                targets["sac_k8_vs_sb3"] = {
                    "target": f">= {SAC_VS_SB3_K8}x SB3 single-seed",
                    "measured": row["vs_sb3"],
                    "met": row["vs_sb3"] >= SAC_VS_SB3_K8,
                }
    common.print_table(
        f"K seeds in one process: env steps/s summed over seeds (medians "
        f"of {repeats}; {threads} torch thread(s))",
        ["task", "case", "steps/s", "CPU ms/step", "x single", "x SB3"],
        [
            [
                r["task"],
                r["case"],
                r["steps_per_s"],
                r["cpu_ms_per_step"],
                r["vs_single"],
                r["vs_sb3"],
            ]
            for r in rows
        ],  # fmt: skip
    )
    return common.result(
        NAME,
        settings={
            "size": size,
            "repeats": repeats,
            "threads": threads,
            "ks": {t: list(k) for t, k in KS.items()},
            "sizes": {t: dataclasses.asdict(s) for t, s in sizes.items()},
            "pong_buffer_size": PONG_BUFFER,
        },
        rows=rows,
        targets=targets,
        notes=[
            "steps/s is summed over the K seeds; x single and x SB3 are "
            "medians of same-round ratios against the single-seed rlteach "
            "train and SB3's single-seed agent"
        ],
        load_before=load0,
        seconds=time.perf_counter() - t0,
    )


if __name__ == "__main__":
    standalone(run)
