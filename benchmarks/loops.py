"""Short training runs of rlteach and Stable-Baselines3, clocked per step.

Each run is a real training run of the library (its ``train``, its
replay, its logging), cut short: ``learning_starts`` uniform-random
steps, ``warmup`` training steps that are not timed, then ``steps``
timed training steps. The clock sits in the training env's ``step``, so
the time between two stamps is a whole loop iteration: act, env step,
store, sample, gradient step, bookkeeping. Evaluation is off on both
sides (it would run inside the timed window).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

from benchmarks import common
from rlteach.errors import RLTeachError

SAC_ENV = "Hopper-v5"
DQN_ENV = "PongNoFrameskip-v4"


@dataclasses.dataclass
class LoopSize:
    learning_starts: int
    warmup: int
    steps: int

    @property
    def total(self) -> int:
        # one more step than the last stamp, so that the stamp exists
        return self.learning_starts + self.warmup + self.steps + 1

    @property
    def start(self) -> int:
        return self.learning_starts + self.warmup


def require_sb3() -> Any:
    try:
        import stable_baselines3
    except ImportError:
        raise RLTeachError(
            'the comparison needs Stable-Baselines3: pip install -e ".[bench]"'
        ) from None
    return stable_baselines3


# -- SAC -------------------------------------------------------------------


def sac_config(size: LoopSize, seed: int, threads: int, run_dir: str):
    """The seed preset on Hopper-v5, cut to ``size``, no evaluation."""
    from rlteach.agents import sac

    return sac.make_config(
        "seed",
        env_id=SAC_ENV,
        seed=seed,
        total_steps=size.total,
        learning_starts=size.learning_starts,
        eval_episodes=0,
        checkpoint_every=10**9,
        progress=False,
        threads=threads,
        run_dir=run_dir,
    )


def rlteach_sac(size: LoopSize, seed: int, threads: int) -> dict:
    from rlteach.agents import sac

    with common.scratch_dir() as tmp:
        cfg = sac_config(size, seed, threads, str(tmp / "run"))
        with common.clocked_training_env(sac) as clocks:
            sac.train(cfg)
    return common.loop_rate(clocks[0], size.start, size.steps)


def sb3_sac(size: LoopSize, seed: int, threads: int) -> dict:
    """SB3's SAC with the same preset values on the same env."""
    require_sb3()
    from rlteach.agents import sb3_sac
    from rlteach.envs import make_env

    common.set_threads(threads)
    with common.scratch_dir() as tmp:
        cfg = sac_config(size, seed, threads, str(tmp))
    env = common.step_clock_env(make_env(SAC_ENV, seed=seed))
    model = sb3_sac.build_model(cfg, env)
    model.learn(total_timesteps=size.total)
    env.close()
    return common.loop_rate(env, size.start, size.steps)


# -- DQN -------------------------------------------------------------------


def dqn_config(
    size: LoopSize, variant: str, seed: int, threads: int, run_dir: str
):
    """The seed's Pong preset (and variant), cut to ``size``.

    Exploration is held at its final 0.02 so that, as in most of a run,
    nearly every step is a greedy forward pass (both sides alike).
    """
    from rlteach.agents import dqn

    return dqn.make_config(
        "pong",
        variant,
        seed=seed,
        total_steps=size.total,
        learning_starts=size.learning_starts,
        eps_start=0.02,
        eps_final=0.02,
        eval_episodes=0,
        checkpoint_every=10**9,
        progress=False,
        threads=threads,
        run_dir=run_dir,
    )


def rlteach_dqn(
    size: LoopSize, variant: str, seed: int, threads: int, **overrides: Any
) -> dict:
    from rlteach.agents import dqn

    with common.scratch_dir() as tmp:
        cfg = dqn_config(size, variant, seed, threads, str(tmp / "run"))
        cfg = dataclasses.replace(cfg, **overrides)
        with common.clocked_training_env(dqn) as clocks:
            dqn.train(cfg)
    return common.loop_rate(clocks[0], size.start, size.steps)


def sb3_dqn(size: LoopSize, variant: str, seed: int, threads: int) -> dict:
    """SB3's DQN with the preset's values; the nearest SB3 config.

    SB3 has none of Double, Dueling, Noisy, Prioritized or C51; it has
    n-step returns, so a variant's ``n_step`` carries over and the rest
    runs as plain DQN.
    """
    require_sb3()
    from stable_baselines3 import DQN

    from rlteach.envs import make_env

    common.set_threads(threads)
    with common.scratch_dir() as tmp:
        cfg = dqn_config(size, variant, seed, threads, str(tmp))
    env = common.step_clock_env(make_env(DQN_ENV, seed=seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3's replay-memory size notice
        model = DQN(
            "CnnPolicy",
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
            exploration_fraction=0.01,
            exploration_initial_eps=cfg.eps_start,
            exploration_final_eps=cfg.eps_final,
            max_grad_norm=cfg.max_grad_norm,
            n_steps=cfg.n_step,
            policy_kwargs=dict(optimizer_kwargs=dict(eps=cfg.adam_eps)),
            seed=seed,
            device="cpu",
            verbose=0,
        )
        model.learn(total_timesteps=size.total)
    env.close()
    del model
    return common.loop_rate(env, size.start, size.steps)
