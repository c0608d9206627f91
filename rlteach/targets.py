r"""Bootstrapped regression targets and target-network updates.

Every function here is one equation of the book: tensors in, tensors out,
no hidden state and no hyperparameter defaults. Targets are returned with
whatever autograd history their inputs carry; agents compute them under
``torch.no_grad()`` and the losses in :mod:`rlteach.losses` detach them.

Throughout, ``done`` means *terminated*: the episode reached a terminal
state of the MDP, whose value is zero. A time-limit *truncation* is not a
terminal state, so it must never be passed as ``done``: the bootstrap
term stays (Pardo et al., 2018, "Time Limits in Reinforcement Learning").
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rlteach.errors import require

__all__ = [
    "ddpg_target",
    "double_q_target",
    "hard_update",
    "nstep_return",
    "smoothed_target_action",
    "soft_q_target",
    "soft_update",
    "TargetPair",
    "td3_target",
    "td_target",
]


def _check_shape(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    """Raise RLTeachError unless ``x`` is a tensor of exactly ``shape``."""
    require(
        isinstance(x, Tensor),
        f"{name} must be a torch.Tensor, got {type(x).__name__}",
    )
    require(
        tuple(x.shape) == tuple(shape),
        f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)}; "
        "pass one value per sample (a [B] vector, not [B, 1])",
    )


def _check_gamma(gamma: float | Tensor, batch: int, name: str) -> None:
    """Validate a discount: a float in [0, 1] or a per-sample [B] tensor.

    Tensor discounts (``gamma**k`` from n-step windows) are checked for
    shape only, so that validation never forces a device sync.
    """
    if isinstance(gamma, Tensor):
        require(
            gamma.dim() == 0 or tuple(gamma.shape) == (batch,),
            f"{name} tensor has shape {tuple(gamma.shape)}, expected "
            f"({batch},) or a scalar",
        )
        return
    require(
        isinstance(gamma, int | float) and not isinstance(gamma, bool),
        f"{name} must be a float or a [B] tensor, got {type(gamma).__name__}",
    )
    require(
        math.isfinite(gamma) and 0.0 <= gamma <= 1.0,
        f"{name}={gamma!r} is outside [0, 1]; use a discount such as 0.99",
    )


def _batch_of(reward: Tensor) -> int:
    """Batch size B of a [B] reward vector (RLTeachError otherwise)."""
    require(
        isinstance(reward, Tensor) and reward.dim() == 1,
        "reward must be a [B] tensor, got "
        f"{tuple(getattr(reward, 'shape', ()))}",
    )
    return reward.shape[0]


def _not_done(done: Tensor, like: Tensor) -> Tensor:
    """``1 - done`` as a float tensor of ``like``'s dtype (bool-safe)."""
    return 1.0 - done.to(like.dtype)


def td_target(
    reward: Tensor, done: Tensor, next_q: Tensor, gamma: float | Tensor
) -> Tensor:
    r"""One-step Q-learning target with a target network (Mnih et al., 2015).

    Parameters
    ----------
    reward : Tensor [B]
        Reward (or n-step return) of each transition.
    done : Tensor [B]
        1 (or True) where the transition *terminated*. Truncation by a time
        limit is not termination and must be passed as 0: the bootstrap is
        kept.
    next_q : Tensor [B, A]
        Target-network action values :math:`Q_{\bar\theta}(s', \cdot)`.
    gamma : float or Tensor [B]
        Discount in [0, 1]; a per-sample tensor (:math:`\gamma^k` from
        :func:`nstep_return`) for multi-step targets.

    Returns
    -------
    Tensor [B]
        The targets :math:`y`.

    Math
    ----
    .. math:: y = r + \gamma (1 - d) \max_{a'} Q_{\bar\theta}(s', a')

    :math:`r` = ``reward``, :math:`d` = ``done``, :math:`\gamma` =
    ``gamma``, :math:`Q_{\bar\theta}(s', \cdot)` = ``next_q``.
    Mnih et al. (2015), Algorithm 1.

    Book: eq-td-target
    """
    require(
        next_q.dim() == 2, f"next_q must be [B, A], got {tuple(next_q.shape)}"
    )
    batch = next_q.shape[0]
    _check_shape(reward, (batch,), "reward")
    _check_shape(done, (batch,), "done")
    _check_gamma(gamma, batch, "gamma")
    return reward + gamma * _not_done(done, reward) * next_q.max(dim=1).values


def double_q_target(
    reward: Tensor,
    done: Tensor,
    next_q_online: Tensor,
    next_q_target: Tensor,
    gamma: float | Tensor,
) -> Tensor:
    r"""Double DQN target (van Hasselt, Guez and Silver, 2016).

    The online network *selects* the next action, the target network
    *evaluates* it, which reduces the overestimation caused by the max.

    Parameters
    ----------
    reward : Tensor [B]
    done : Tensor [B]
        Terminated flags (never truncation; see :func:`td_target`).
    next_q_online : Tensor [B, A]
        Online-network values :math:`Q_\theta(s', \cdot)`.
    next_q_target : Tensor [B, A]
        Target-network values :math:`Q_{\bar\theta}(s', \cdot)`.
    gamma : float or Tensor [B]

    Returns
    -------
    Tensor [B]

    Math
    ----
    .. math::
        a^* = \arg\max_{a'} Q_\theta(s', a'), \qquad
        y = r + \gamma (1 - d) Q_{\bar\theta}(s', a^*)

    :math:`Q_\theta` = ``next_q_online``, :math:`Q_{\bar\theta}` =
    ``next_q_target``, :math:`a^*` = ``best``; other symbols as in
    :func:`td_target`.

    Book: eq-double-q-target
    """
    require(
        next_q_online.dim() == 2,
        f"next_q_online must be [B, A], got {tuple(next_q_online.shape)}",
    )
    batch = next_q_online.shape[0]
    _check_shape(next_q_target, tuple(next_q_online.shape), "next_q_target")
    _check_shape(reward, (batch,), "reward")
    _check_shape(done, (batch,), "done")
    _check_gamma(gamma, batch, "gamma")
    best = next_q_online.argmax(dim=1, keepdim=True)
    value = next_q_target.gather(1, best).squeeze(1)
    return reward + gamma * _not_done(done, reward) * value


def nstep_return(
    rewards: Tensor, dones: Tensor, gamma: float
) -> tuple[Tensor, Tensor]:
    r"""Truncated n-step return and its bootstrap discount.

    Sutton and Barto (2018), eq. 7.1, as used by Rainbow (Hessel et al.,
    2018). The sum stops *after* the first terminated step: its reward
    counts, later rewards (another episode) do not, and the bootstrap
    discount becomes 0.

    Parameters
    ----------
    rewards : Tensor [B, n]
        Rewards :math:`r_{t+k}` for :math:`k = 0, \dots, n-1`.
    dones : Tensor [B, n]
        Terminated flags of the same steps. A window cut short by a time
        limit must be shortened by the caller, not marked done:
        truncation never zeroes the bootstrap.
    gamma : float
        Discount in [0, 1].

    Returns
    -------
    returns : Tensor [B]
        :math:`R^{(n)}_t`.
    discounts : Tensor [B]
        :math:`\gamma^n` if no step of the window terminated, else 0; the
        ``gamma`` to pass to :func:`td_target`.

    Math
    ----
    .. math::
        R^{(n)}_t = \sum_{k=0}^{n-1} \gamma^k r_{t+k}
                    \prod_{j<k} (1 - d_{t+j}), \qquad
        \Gamma_t = \gamma^n \prod_{k<n} (1 - d_{t+k})

    :math:`r_{t+k}` = ``rewards[:, k]``, :math:`d_{t+k}` = ``dones[:, k]``,
    :math:`\prod_{j<k}(1 - d_{t+j})` = ``alive[:, k]``,
    :math:`R^{(n)}_t` = ``returns``, :math:`\Gamma_t` = ``discounts``.

    Book: eq-nstep-return
    """
    require(
        rewards.dim() == 2 and rewards.shape[1] >= 1,
        f"rewards must be [B, n] with n >= 1, got {tuple(rewards.shape)}",
    )
    _check_shape(dones, tuple(rewards.shape), "dones")
    _check_gamma(gamma, rewards.shape[0], "gamma")
    n = rewards.shape[1]
    d = dones.to(rewards.dtype)
    alive = (torch.cumsum(d, dim=1) - d) == 0  # no termination before k
    powers = gamma ** torch.arange(n, dtype=rewards.dtype, device=d.device)
    returns = (rewards * powers * alive).sum(dim=1)
    survived = (d.sum(dim=1) == 0).to(rewards.dtype)
    discounts = gamma**n * survived
    return returns, discounts


def soft_q_target(
    reward: Tensor,
    done: Tensor,
    next_q1: Tensor,
    next_q2: Tensor,
    next_log_pi: Tensor,
    alpha: float | Tensor,
    gamma: float | Tensor,
) -> Tensor:
    r"""Soft Bellman target of SAC with clipped double Q.

    Haarnoja et al. (2018b, "Soft Actor-Critic Algorithms and
    Applications"): the soft value :math:`V(s') = Q(s', a') - \alpha \log
    \pi(a' \mid s')` inside the Bellman backup, with the minimum of two
    target critics (Fujimoto et al., 2018) as in that paper's algorithm;
    the next action is sampled from the current policy,
    :math:`a' \sim \pi(\cdot \mid s')`.

    Parameters
    ----------
    reward, done : Tensor [B]
        ``done`` is terminated (never truncation; see :func:`td_target`).
    next_q1, next_q2 : Tensor [B]
        Target critics :math:`Q_{\bar\theta_i}(s', a')`.
    next_log_pi : Tensor [B]
        :math:`\log \pi(a' \mid s')` of the sampled next action.
    alpha : float or Tensor []
        Temperature :math:`\alpha \ge 0` (pass a learned one detached).
    gamma : float or Tensor [B]

    Returns
    -------
    Tensor [B]

    Math
    ----
    .. math::
        y = r + \gamma (1 - d) \Big(\min_{i=1,2} Q_{\bar\theta_i}(s', a')
            - \alpha \log \pi(a' \mid s')\Big)

    :math:`Q_{\bar\theta_i}` = ``next_q1``, ``next_q2``; :math:`\log\pi` =
    ``next_log_pi``; :math:`\alpha` = ``alpha``.

    Book: eq-soft-q-target
    """
    batch = _batch_of(reward)
    _check_shape(done, (batch,), "done")
    _check_shape(next_q1, (batch,), "next_q1")
    _check_shape(next_q2, (batch,), "next_q2")
    _check_shape(next_log_pi, (batch,), "next_log_pi")
    _check_gamma(gamma, batch, "gamma")
    if not isinstance(alpha, Tensor):
        require(alpha >= 0.0, f"alpha={alpha!r} must be >= 0")
    soft_v = torch.minimum(next_q1, next_q2) - alpha * next_log_pi
    return reward + gamma * _not_done(done, reward) * soft_v


def ddpg_target(
    reward: Tensor, done: Tensor, next_q: Tensor, gamma: float | Tensor
) -> Tensor:
    r"""DDPG critic target (Lillicrap et al., 2016, Algorithm 1).

    Parameters
    ----------
    reward, done : Tensor [B]
        ``done`` is terminated (never truncation; see :func:`td_target`).
    next_q : Tensor [B]
        Target critic at the target actor's action,
        :math:`Q_{\bar\theta}(s', \mu_{\bar\phi}(s'))`.
    gamma : float or Tensor [B]

    Returns
    -------
    Tensor [B]

    Math
    ----
    .. math:: y = r + \gamma (1 - d) Q_{\bar\theta}(s', \mu_{\bar\phi}(s'))

    :math:`Q_{\bar\theta}(s', \mu_{\bar\phi}(s'))` = ``next_q``.

    Book: eq-ddpg-target
    """
    batch = _batch_of(reward)
    _check_shape(done, (batch,), "done")
    _check_shape(next_q, (batch,), "next_q")
    _check_gamma(gamma, batch, "gamma")
    return reward + gamma * _not_done(done, reward) * next_q


def td3_target(
    reward: Tensor,
    done: Tensor,
    next_q1: Tensor,
    next_q2: Tensor,
    gamma: float | Tensor,
) -> Tensor:
    r"""TD3's clipped double-Q target (Fujimoto, van Hoof and Meger, 2018).

    Parameters
    ----------
    reward, done : Tensor [B]
        ``done`` is terminated (never truncation; see :func:`td_target`).
    next_q1, next_q2 : Tensor [B]
        Both target critics at the smoothed target action
        :math:`\tilde a'` (:func:`smoothed_target_action`).
    gamma : float or Tensor [B]

    Returns
    -------
    Tensor [B]

    Math
    ----
    .. math::
        y = r + \gamma (1 - d) \min_{i=1,2} Q_{\bar\theta_i}(s', \tilde a')

    :math:`Q_{\bar\theta_i}(s', \tilde a')` = ``next_q1``, ``next_q2``.

    Book: eq-td3-target
    """
    batch = _batch_of(reward)
    _check_shape(done, (batch,), "done")
    _check_shape(next_q1, (batch,), "next_q1")
    _check_shape(next_q2, (batch,), "next_q2")
    _check_gamma(gamma, batch, "gamma")
    next_q = torch.minimum(next_q1, next_q2)
    return reward + gamma * _not_done(done, reward) * next_q


def smoothed_target_action(
    action: Tensor,
    noise_std: float,
    noise_clip: float,
    generator: torch.Generator | None = None,
) -> Tensor:
    r"""TD3 target policy smoothing (Fujimoto et al., 2018).

    Actions are assumed normalised to :math:`[-1, 1]` (the library's
    actors end in ``tanh``; environments are rescaled), so the clip to the
    action range is a clip to :math:`[-1, 1]`.

    Parameters
    ----------
    action : Tensor [B, D]
        Target actor's action :math:`\mu_{\bar\phi}(s')`.
    noise_std : float
        :math:`\sigma \ge 0` of the Gaussian noise (0.2 in the paper).
    noise_clip : float
        :math:`c \ge 0`, bound on each noise component (0.5 in the paper).
    generator : torch.Generator, optional
        Source of the noise, for reproducible draws.

    Returns
    -------
    Tensor [B, D]
        :math:`\tilde a'`, in :math:`[-1, 1]`.

    Math
    ----
    .. math::
        \tilde a' = \operatorname{clip}\big(\mu_{\bar\phi}(s') +
        \operatorname{clip}(\epsilon, -c, c), -1, 1\big), \qquad
        \epsilon \sim \mathcal N(0, \sigma^2)

    :math:`\mu_{\bar\phi}(s')` = ``action``, :math:`\sigma` =
    ``noise_std``, :math:`c` = ``noise_clip``, :math:`\epsilon` = ``noise``.

    Book: eq-td3-smoothing
    """
    require(
        action.dim() == 2, f"action must be [B, D], got {tuple(action.shape)}"
    )
    for value, name in [(noise_std, "noise_std"), (noise_clip, "noise_clip")]:
        require(
            math.isfinite(value) and value >= 0.0,
            f"{name}={value!r} must be a finite number >= 0",
        )
    noise = torch.randn(
        action.shape,
        generator=generator,
        dtype=action.dtype,
        device=action.device,
    )
    noise = (noise * noise_std).clamp(-noise_clip, noise_clip)
    return (action + noise).clamp(-1.0, 1.0)


def _paired_tensors(
    target: nn.Module, online: nn.Module
) -> list[tuple[Tensor, Tensor]]:
    """Matching (target, online) parameters and buffers, checked by name."""
    pairs = []
    for kind in ("parameters", "buffers"):
        t_named = dict(getattr(target, f"named_{kind}")())
        o_named = dict(getattr(online, f"named_{kind}")())
        require(
            t_named.keys() == o_named.keys(),
            f"target and online networks have different {kind}: "
            f"{sorted(t_named.keys() ^ o_named.keys())}; build the target "
            "as a copy of the online network (copy.deepcopy)",
        )
        for name, t in t_named.items():
            o = o_named[name]
            require(
                t.shape == o.shape,
                f"{kind[:-1]} {name!r} has shape {tuple(t.shape)} in the "
                f"target but {tuple(o.shape)} in the online network",
            )
            pairs.append((t, o))
    return pairs


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    r"""Polyak averaging of a target network, in place.

    Lillicrap et al. (2016); Haarnoja et al. (2018b). Updates parameters
    *and* floating-point buffers (e.g. batch-norm statistics); integer
    buffers (counters) are copied. ``tau == 1`` is exactly
    :func:`hard_update`. The seed report writes
    :math:`\tau\theta + (1 - \tau\bar\theta)`; the bracket is misplaced
    there, the update below is the papers'.

    Parameters
    ----------
    target : nn.Module
        :math:`\bar\theta`, overwritten.
    online : nn.Module
        :math:`\theta`, read only; same architecture as ``target``.
    tau : float
        Step size in (0, 1] (0.005 in the seed report).

    Math
    ----
    .. math:: \bar\theta \leftarrow \tau \theta + (1 - \tau) \bar\theta

    :math:`\bar\theta` = each tensor of ``target``, :math:`\theta` = the
    tensor of the same name in ``online``, :math:`\tau` = ``tau``.

    Book: eq-polyak
    """
    TargetPair(target, online).soft_update(tau)


class TargetPair:
    r"""A target network and its online network, matched name by name once.

    :func:`soft_update` matches the two networks' tensors by name on every
    call; for SAC's twin critics that matching costs three times the
    averaging itself. An agent builds the pair once, beside its target
    network, and calls :meth:`soft_update` after each gradient step: the
    same update, on the same tensors (loading a checkpoint copies into
    them, so the pair stays valid).
    """

    def __init__(self, target: nn.Module, online: nn.Module) -> None:
        self._pairs = _paired_tensors(target, online)
        floats = [(t, o) for t, o in self._pairs if t.is_floating_point()]
        # target and online float tensors, as the two lists foreach takes
        self._t = [t for t, _ in floats]
        self._o = [o for _, o in floats]
        self._others = [
            (t, o) for t, o in self._pairs if not t.is_floating_point()
        ]

    def soft_update(self, tau: float) -> None:
        r""":math:`\bar\theta \leftarrow \tau \theta + (1 - \tau)
        \bar\theta` for every tensor (integer buffers copied)."""
        require(
            isinstance(tau, int | float) and 0.0 < tau <= 1.0,
            f"tau={tau!r} is outside (0, 1]; use e.g. 0.005 (tau=1 copies)",
        )
        if tau == 1.0:
            self.hard_update()
            return
        with torch.no_grad():
            if self._t:
                torch._foreach_lerp_(self._t, self._o, tau)
            for t, o in self._others:
                t.copy_(o)

    def hard_update(self) -> None:
        r""":math:`\bar\theta \leftarrow \theta` for every tensor."""
        with torch.no_grad():
            for t, o in self._pairs:
                t.copy_(o)


def hard_update(target: nn.Module, online: nn.Module) -> None:
    r"""Copy the online network into the target network, in place.

    Mnih et al. (2015): every :math:`C` steps, :math:`\bar\theta
    \leftarrow \theta`. Copies parameters and buffers.

    Parameters
    ----------
    target : nn.Module
        :math:`\bar\theta`, overwritten.
    online : nn.Module
        :math:`\theta`, read only.

    Math
    ----
    .. math:: \bar\theta \leftarrow \theta

    Book: eq-polyak
    """
    TargetPair(target, online).hard_update()
