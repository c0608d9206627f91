r"""One seed, four independent random streams.

A run has one ``seed``. Drawing everything from
``np.random.default_rng(seed)`` in several places would tie the streams
together: two generators made from the same seed produce the same numbers,
so on CartPole the j-th uniform warm-up action would be a function of the
j-th index the replay samples. :func:`seed_streams` instead splits the seed
with ``np.random.SeedSequence(seed).spawn(4)`` into four children whose
outputs are independent for every practical purpose (``SeedSequence``
hashes the seed with each child's spawn key into unrelated generator
states):

========== =================================================================
stream     draws
========== =================================================================
env        the training env's reset seeds (:func:`episode_seed` of
           :attr:`SeedStreams.env_seed`) and its action space
agent      exploration: warm-up actions, epsilon-greedy coins, action noise
replay     the replay buffer's sampled indices (and prioritized strata)
evaluation the evaluation env's reset seeds and evaluation-epsilon coins
========== =================================================================

The torch generator (network initialisation, NoisyLinear noise, SAC's
sampled actions) stays ``torch.manual_seed(seed)``.

Exact resume: the agent's and the replay's generators are saved in every
checkpoint (the agent's state, the replay's state) and restored. The env
and evaluation streams have no state to save: each training episode is
reset with a seed computed from its index, and every evaluation starts its
generator afresh from the evaluation stream, so two evaluations of the same
policy agree.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rlteach.errors import require

STREAMS = ("env", "agent", "replay", "evaluation")


def _int_seed(seq: np.random.SeedSequence) -> int:
    """A non-negative 31-bit int from ``seq`` (gymnasium's reset seeds)."""
    return int(seq.generate_state(1, np.uint32)[0]) & 0x7FFF_FFFF


@dataclasses.dataclass(frozen=True)
class SeedStreams:
    """The four child sequences of one run seed (see the module doc)."""

    seed: int
    env: np.random.SeedSequence
    agent: np.random.SeedSequence
    replay: np.random.SeedSequence
    evaluation: np.random.SeedSequence

    @property
    def env_seed(self) -> int:
        """Base seed of the training env (its resets and action space)."""
        return _int_seed(self.env)

    @property
    def eval_seed(self) -> int:
        """Seed of the evaluation env; evaluation episode i resets with
        ``eval_seed + i``."""
        return _int_seed(self.evaluation)

    def agent_rng(self) -> np.random.Generator:
        """A new generator on the agent's exploration stream."""
        return np.random.default_rng(self.agent)

    def eval_rng(self) -> np.random.Generator:
        """A new generator on the evaluation stream (one per evaluation,
        always the same numbers)."""
        return np.random.default_rng(self.evaluation)


def seed_streams(seed: int) -> SeedStreams:
    """Split a run's ``seed`` into its env, agent, replay and evaluation
    streams with ``np.random.SeedSequence(seed).spawn(4)``."""
    require(
        isinstance(seed, int | np.integer) and seed >= 0,
        f"seed must be an integer >= 0, got {seed!r}",
    )
    children = np.random.SeedSequence(int(seed)).spawn(len(STREAMS))
    return SeedStreams(int(seed), *children)
