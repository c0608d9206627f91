r"""DDPG, the seed's baseline, and TD3 on the same code.

DDPG (Lillicrap et al., 2016) learns a deterministic actor
:math:`\mu_\phi(s)` by following the critic's action gradient
(:func:`rlteach.losses.ddpg_actor_loss`), regresses the critic on
:math:`r + \gamma Q_{\bar\theta}(s', \mu_{\bar\phi}(s'))`
(:func:`rlteach.targets.ddpg_target`) and explores with Gaussian noise on
its action. As in the seed (4.2.1), its critic is SAC's and its actor two
256-unit layers with a ``tanh`` output.

TD3 (Fujimoto, van Hoof and Meger, 2018) is ``algo="td3"``: the same loop
with its three fixes switched on,

- clipped double Q: twin critics, the target takes their minimum
  (:func:`rlteach.targets.td3_target`);
- target policy smoothing: clipped noise on the target action
  (:func:`rlteach.targets.smoothed_target_action`);
- delayed updates: the actor and the target networks move once every
  ``policy_delay`` critic steps.

The off-policy loop (acting, replay, evaluation, logging, checkpoints) is
:func:`rlteach.agents.sac.train_loop`, shared with SAC.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from rlteach import losses, targets
from rlteach.agents.sac import (
    OffPolicyConfig,
    action_bounds,
    config_from_checkpoint,
    config_from_preset,
    default_run_dir,
    env_action,
    make_env_pair,
    resolve_device,
    train_loop,
)
from rlteach.errors import RLTeachError, require
from rlteach.nets.critics import DeterministicActor, QCritic, TwinQ
from rlteach.nets.modes import frozen, training_mode
from rlteach.training.checkpoint import (
    complete_weights_only,
    generator_state,
    load_checkpoint,
    load_state_checked,
    set_generator_state,
)
from rlteach.training.run import RunRecord
from rlteach.training.seeding import seed_streams

ALGOS = ("ddpg", "td3")


@dataclasses.dataclass
class DDPGConfig(OffPolicyConfig):
    """Everything that defines a DDPG or TD3 run.

    The shared fields are :class:`~rlteach.agents.sac.OffPolicyConfig`'s;
    their defaults are the seed's DDPG (4.2.1: SAC's hyperparameters
    without the temperature). The fields below add the algorithm, the
    exploration noise and TD3's published smoothing and delay values,
    used only when ``algo="td3"``. ``DDPG_PRESETS`` names the settings;
    :func:`make_config` builds one with overrides.
    """

    algo: Literal["ddpg", "td3"] = "ddpg"
    """'ddpg': one critic, no smoothing, no delay; 'td3': all three fixes."""
    exploration_noise: float = 0.1
    """Std of the Gaussian noise added to the actor's [-1, 1] action."""
    policy_noise: float = 0.2
    """TD3: std of the target policy smoothing noise."""
    noise_clip: float = 0.5
    """TD3: bound on each component of the smoothing noise."""
    policy_delay: int = 2
    """TD3: critic steps per actor (and target) step."""

    def validate(self) -> DDPGConfig:
        """Refuse bad values with a message naming the field."""
        require(
            self.algo in ALGOS,
            f"algo must be 'ddpg' or 'td3', got {self.algo!r}",
        )
        for name in ("exploration_noise", "policy_noise", "noise_clip"):
            value = getattr(self, name)
            require(value >= 0, f"{name} must be >= 0, got {value}")
        require(
            self.policy_delay >= 1,
            f"policy_delay must be >= 1, got {self.policy_delay}",
        )
        self.validate_common()
        return self

    def default_run_dir(self) -> Path:
        return default_run_dir(self.algo, self)


_SEED = dict(
    lr=3e-4,
    gamma=0.99,
    batch_size=32,
    buffer_size=1_000_000,
    tau=0.005,
    target_update="soft",
    learning_starts=10_000,
    exploration_noise=0.1,
)

# The seed's DDPG setting (4.2.1), batch 256 as most published results use,
# and a setting that solves Pendulum-v1 in a few minutes on a laptop.
DDPG_PRESETS: dict[str, dict] = {
    "seed": _SEED,
    "standard": dict(_SEED, batch_size=256),
    "pendulum": dict(
        env_id="Pendulum-v1",
        total_steps=20_000,
        lr=1e-3,
        batch_size=256,
        buffer_size=100_000,
        learning_starts=1_000,
        checkpoint_every=5_000,
    ),
}
PRESETS = DDPG_PRESETS


def make_config(preset: str = "seed", **overrides) -> DDPGConfig:
    """A :class:`DDPGConfig` from a preset name and field overrides (pass
    ``algo="td3"`` for TD3)."""
    return config_from_preset(
        DDPGConfig, DDPG_PRESETS, "DDPG/TD3", preset, overrides
    )


class DDPGAgent:
    """Actor, critic(s), their targets and one gradient step of DDPG/TD3.

    Parameters
    ----------
    cfg : DDPGConfig
    obs_dim, act_dim : int
        Observation size and action dimension.
    action_low, action_high : array of shape [act_dim], optional
        The env's Box bounds (default [-1, 1]); see :meth:`act`.
    """

    def __init__(
        self,
        cfg: DDPGConfig,
        obs_dim: int,
        act_dim: int,
        action_low: Any = None,
        action_high: Any = None,
    ) -> None:
        self.cfg = cfg
        self.td3 = cfg.algo == "td3"
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.device = resolve_device(cfg.device)
        self.action_low, self.action_high = action_bounds(
            act_dim, action_low, action_high
        )
        hidden = tuple(cfg.hidden)
        noisy = dict(noisy=cfg.noisy, sigma0=cfg.sigma0)
        self.actor = DeterministicActor(obs_dim, act_dim, hidden, **noisy)
        critic_cls = TwinQ if self.td3 else QCritic
        self.critic = critic_cls(obs_dim, act_dim, hidden, **noisy)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_pair = targets.TargetPair(self.actor_target, self.actor)
        self.critic_pair = targets.TargetPair(self.critic_target, self.critic)
        self.critic_params = list(self.critic.parameters())
        # fused=True: one kernel per Adam step (as SAC and DQN)
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critic.parameters(), lr=cfg.lr, fused=True
        )
        self.metric_names = (
            ["critic1_loss", "critic2_loss", "actor_loss", "q_mean"]
            if self.td3
            else ["critic_loss", "actor_loss", "q_mean"]
        )
        self.rng = seed_streams(cfg.seed).agent_rng()  # exploration
        self.gradient_steps = 0
        self._actor_loss = torch.zeros((), device=self.device)

    # -- acting ---------------------------------------------------------
    def random_action(self) -> np.ndarray:
        """A uniform action in [-1, 1]^D (before ``learning_starts``)."""
        return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)

    def policy_action(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        r"""An action in [-1, 1]^D: :math:`\mu(s)`, plus clipped Gaussian
        noise when exploring (mean NoisyLinear weights when not)."""
        with training_mode(self.actor, explore), torch.inference_mode():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            action = self.actor(o.unsqueeze(0))[0].cpu().numpy()
        if explore and self.cfg.exploration_noise > 0:
            noise = self.rng.normal(
                0.0, self.cfg.exploration_noise, self.act_dim
            )
            action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
        return action

    def to_env(self, action: np.ndarray) -> np.ndarray:
        """Map a [-1, 1] action onto the env's Box."""
        return env_action(action, self.action_low, self.action_high)

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """One action for one observation, in the env's own bounds."""
        return self.to_env(self.policy_action(obs, explore))

    # -- learning -------------------------------------------------------
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> tuple:
        """``(q,)`` for DDPG's critic, ``(q1, q2)`` for TD3's twins."""
        out = self.critic(obs, action)
        return out if self.td3 else (out,)

    def update(self, batch) -> torch.Tensor:
        """One critic step, and an actor and target step every
        ``policy_delay`` critic steps (every step for DDPG).

        Returns the metrics named by ``metric_names`` as one tensor, left
        on the device.
        """
        cfg = self.cfg
        if cfg.noisy:
            for net in (
                self.actor,
                self.critic,
                self.actor_target,
                self.critic_target,
            ):
                net.reset_noise()
        b = batch.to(self.device, non_blocking=True)

        with torch.no_grad():
            next_action = self.actor_target(b.next_obs)
            if self.td3:
                next_action = targets.smoothed_target_action(
                    next_action, cfg.policy_noise, cfg.noise_clip
                )
                next_q1, next_q2 = self.critic_target(b.next_obs, next_action)
                y = targets.td3_target(
                    b.reward, b.done, next_q1, next_q2, b.discount
                )
            else:
                next_q = self.critic_target(b.next_obs, next_action)
                y = targets.ddpg_target(b.reward, b.done, next_q, b.discount)
        qs = self.q_values(b.obs, b.action)
        critic_losses = [losses.bellman_loss(q, y, "mse") for q in qs]
        self.critic_optimizer.zero_grad(set_to_none=True)
        sum(critic_losses).backward()
        self.critic_optimizer.step()
        self.gradient_steps += 1

        delay = cfg.policy_delay if self.td3 else 1
        if self.gradient_steps % delay == 0:
            # TD3 follows the first critic only, as in its paper.
            with frozen(self.critic_params):
                q_pi = self.q_values(b.obs, self.actor(b.obs))[0]
                actor_loss = losses.ddpg_actor_loss(q_pi)
                self.actor_optimizer.zero_grad(set_to_none=True)
                actor_loss.backward()
            self.actor_optimizer.step()
            self._actor_loss = actor_loss.detach()
            if cfg.target_update == "soft":
                self.actor_pair.soft_update(cfg.tau)
                self.critic_pair.soft_update(cfg.tau)
        if (
            cfg.target_update == "hard"
            and self.gradient_steps % cfg.target_update_every == 0
        ):
            self.actor_pair.hard_update()
            self.critic_pair.hard_update()
        q_mean = torch.stack([q.detach().mean() for q in qs]).mean()
        return torch.stack(
            [
                *(loss.detach() for loss in critic_losses),
                self._actor_loss,
                q_mean,
            ]
        )

    # -- checkpoints ----------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_loss": self._actor_loss.cpu(),
            "agent_rng": generator_state(self.rng),
            "gradient_steps": self.gradient_steps,
        }

    def load_state_dict(self, state: dict, path: Path | str = "") -> None:
        for name, what in [
            ("actor", "actor"),
            ("critic", "critic"),
            ("actor_target", "target actor"),
            ("critic_target", "target critic"),
        ]:
            load_state_checked(getattr(self, name), state[name], what, path)
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self._actor_loss = state["actor_loss"].to(self.device)
        set_generator_state(self.rng, state["agent_rng"])
        self.gradient_steps = int(state["gradient_steps"])


def train(
    cfg: DDPGConfig,
    resume: bool = False,
    stop_at: int | None = None,
    overwrite: bool = False,
    seeds: list[int] | None = None,
) -> RunRecord:
    """Train DDPG or TD3 (``cfg.algo``) and write its run folder.

    ``resume``, ``stop_at``, ``overwrite`` and ``seeds`` work as in
    :func:`rlteach.agents.sac.train`.
    """
    if seeds is not None:
        from rlteach.agents.batched_offpolicy import train_ddpg_seeds

        return train_ddpg_seeds(cfg, seeds, resume, stop_at, overwrite)
    cfg.validate()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    env, eval_env = make_env_pair(cfg, cfg.algo.upper())
    space = env.action_space
    torch.manual_seed(cfg.seed)
    agent = DDPGAgent(
        cfg,
        env.observation_space.shape[0],
        space.shape[0],
        space.low,
        space.high,
    )
    return train_loop(
        cfg, agent, env, eval_env, cfg.algo, resume, stop_at, overwrite
    )


def load(path: str | Path, device: str = "cpu") -> DDPGAgent:
    """A trained DDPG or TD3 agent from a run folder or checkpoint file."""
    from rlteach.agents import checkpoint_path

    path = checkpoint_path(path)
    ckpt = load_checkpoint(path)
    if ckpt.get("algo") not in ALGOS:
        raise RLTeachError(
            f"{path} is a {ckpt.get('algo')} checkpoint, not ddpg or td3"
        )
    cfg = config_from_checkpoint(DDPGConfig, ckpt["config"])
    cfg = dataclasses.replace(cfg, device=device)
    agent = DDPGAgent(
        cfg,
        int(ckpt["obs_dim"]),
        int(ckpt["act_dim"]),
        ckpt["action_low"],
        ckpt["action_high"],
    )
    state = complete_weights_only(ckpt["agent"], agent.state_dict())
    agent.load_state_dict(state, path)
    return agent
