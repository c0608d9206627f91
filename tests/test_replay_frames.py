"""FrameReplay against the stacks gymnasium's FrameStackObservation made."""

import io

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import FrameStackObservation

from rlteach.errors import RLTeachError
from rlteach.replay import FrameReplay, PrioritizedReplay, SumTree


def encode(frame_id):
    """A distinct 84x84 frame; its id is readable from three pixels."""
    f = np.full((84, 84), (frame_id * 37) % 251, np.uint8)
    f[0, 0], f[0, 1], f[0, 2] = frame_id & 255, (frame_id >> 8) & 255, 0
    f[1:, 0] = np.arange(83, dtype=np.uint8) + frame_id % 7
    return f


def decode(frame):
    return int(frame[0, 0]) + 256 * int(frame[0, 1])


class FrameEnv(gym.Env):
    """Emits a fresh frame each step; episode lengths follow a schedule.

    Each schedule entry is (length, ends by termination?); the episode
    ends after that many steps by termination or truncation.
    """

    observation_space = gym.spaces.Box(0, 255, (84, 84), np.uint8)
    action_space = gym.spaces.Discrete(4)

    def __init__(self, schedule):
        self.schedule = list(schedule)
        self.episode = -1
        self.next_id = 1

    def _frame(self):
        f = encode(self.next_id)
        self.next_id += 1
        return f

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        length, by_term = self.schedule[self.episode % len(self.schedule)]
        end = self.t >= length
        reward = float((self.next_id % 5) - 2)
        return self._frame(), reward, end and by_term, end and not by_term, {}


SCHEDULE = [
    (5, True),
    (1, False),
    (3, False),
    (7, True),
    (2, True),
    (4, False),
]


def rollout(n_transitions, schedule=SCHEDULE, seed=0):
    """(obs, action, reward, next_obs, terminated, truncated) stacks."""
    env = FrameStackObservation(FrameEnv(schedule), 4, padding_type="reset")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    while len(out) < n_transitions:
        a = int(rng.integers(4))
        nxt, r, term, trunc, _ = env.step(a)
        out.append((obs, a, r, nxt, term, trunc))
        obs = nxt if not (term or trunc) else env.reset()[0]
    return out


def reference(trans, t, n, gamma):
    """Naive n-step target of transition t, or None while pending."""
    total = 0.0
    for j in range(n):
        if t + j >= len(trans):
            return None
        obs, a, r, nxt, term, trunc = trans[t + j]
        total += gamma**j * r
        if term or trunc or j == n - 1:
            done = float(term)
            return total, nxt, done, gamma ** (j + 1) * (1 - done)
    raise AssertionError


def ids(stack):
    return {decode(f) for f in stack}


def check_buffer(buf, trans, slot_of, n, gamma):
    """valid_mask equals the data rule; every valid slot equals gymnasium.

    A transition is sampleable iff its slot still holds it, its n-step
    window has been played out, and every frame its obs and n-step
    next_obs need is still somewhere in the buffer.
    """
    stored = {decode(f) for f in buf.frames} - {0}
    owner = {}
    for t, s in enumerate(slot_of):
        owner[s] = t  # later transitions overwrite earlier ones
    expected = np.zeros(buf.capacity, bool)
    for s, t in owner.items():
        if buf.slot_kind[s] != 1 or decode(buf.frames[s]) != decode(
            trans[t][0][-1]
        ):
            continue  # overwritten by a final frame / newer transition
        target = reference(trans, t, n, gamma)
        if target is None:
            continue
        if ids(trans[t][0]) | ids(target[1]) <= stored:
            expected[s] = True
    mask = buf.valid_mask()
    assert mask.tolist() == expected.tolist()
    valid = np.flatnonzero(mask)
    if valid.size == 0:
        return 0
    b = buf.gather(valid)
    for row, s in enumerate(valid):
        t = owner[s]
        ret, nxt, done, disc = reference(trans, t, n, gamma)
        assert np.array_equal(b.obs[row].numpy(), trans[t][0])
        assert np.array_equal(b.next_obs[row].numpy(), nxt)
        assert b.action[row].item() == trans[t][1]
        assert b.reward[row].item() == pytest.approx(ret, abs=1e-5)
        assert b.done[row].item() == done
        assert b.discount[row].item() == pytest.approx(disc, rel=1e-6)
    return valid.size


@pytest.mark.parametrize("n_step", [1, 3])
def test_stacks_match_frame_stack_observation_without_wrap(n_step):
    trans = rollout(40)
    buf = FrameReplay(64, n_step=n_step, gamma=0.9)
    slot_of = [buf.add(*tr) for tr in trans]
    assert len(buf) == 40
    # one extra slot per finished episode holds its final frame
    assert check_buffer(buf, trans, slot_of, n_step, 0.9) > 20


@pytest.mark.parametrize("n_step", [1, 3])
def test_stacks_match_frame_stack_observation_across_wrap(n_step):
    trans = rollout(90, seed=1)
    buf = FrameReplay(23, n_step=n_step, gamma=0.8, seed=1)
    slot_of = []
    for t, tr in enumerate(trans):
        slot_of.append(buf.add(*tr))
        if t >= 20:  # every step of several laps of the ring
            check_buffer(buf, trans, slot_of, n_step, 0.8)


def test_history_overwritten_slots_are_excluded_but_cut_ones_kept():
    # one long episode: after the wrap the oldest slots lose history
    trans = rollout(30, schedule=[(100, True)])
    buf = FrameReplay(10, n_step=1)
    for tr in trans:
        buf.add(*tr)
    mask = buf.valid_mask()
    # newest slot is the final-frame slot; oldest 3 transitions lack history
    oldest = (buf._newest + 1) % 10
    lost = [(oldest + j) % 10 for j in range(3)]
    assert not mask[lost].any()
    assert mask.sum() == 10 - 1 - 3
    # an episode start needs no history: a 1-step episode right after
    trans2 = rollout(9, schedule=[(1, False), (2, True)])
    buf2 = FrameReplay(6, n_step=1)
    slot_of = [buf2.add(*tr) for tr in trans2]
    check_buffer(buf2, trans2, slot_of, 1, 0.99)
    starts = np.flatnonzero((buf2.slot_kind == 1) & (buf2.history == 0))
    assert buf2.valid_mask()[starts].all()


def test_truncated_window_bootstraps_from_final_stack():
    trans = rollout(6, schedule=[(2, False), (10, True)])
    buf = FrameReplay(32, n_step=3, gamma=0.5)
    for tr in trans:
        buf.add(*tr)
    b = buf.gather([0])  # steps 0, 1 then the time limit: k = 2
    assert b.discount.item() == pytest.approx(0.25)
    assert b.done.item() == 0.0
    assert np.array_equal(b.next_obs[0].numpy(), trans[1][3])
    assert b.reward.item() == pytest.approx(trans[0][2] + 0.5 * trans[1][2])


def test_add_rejects_inconsistent_stacks():
    trans = rollout(4, schedule=[(10, True)])
    buf = FrameReplay(8)
    obs, a, r, nxt, term, trunc = trans[0]
    with pytest.raises(RLTeachError, match="uint8"):
        buf.add(obs.astype(np.float32), a, r, nxt, term, trunc)
    with pytest.raises(RLTeachError, match="shapes"):
        buf.add(obs[:3], a, r, nxt, term, trunc)
    with pytest.raises(RLTeachError, match="shifted"):
        buf.add(obs, a, r, trans[2][3], term, trunc)
    zero_padded = obs.copy()
    zero_padded[:3] = 0
    with pytest.raises(RLTeachError, match="padding_type='reset'"):
        zp_next = np.concatenate([zero_padded[1:], nxt[-1:]])
        buf.add(zero_padded, a, r, zp_next, term, trunc)
    buf.add(*trans[0])
    with pytest.raises(RLTeachError, match="does not continue"):
        buf.add(*trans[2])
    buf.add(*trans[1])


def test_memory_per_transition_fits_the_seed_3m_buffer():
    small, big = FrameReplay(100), FrameReplay(200)
    per_slot = (big.nbytes - small.nbytes) / 100
    assert per_slot == small.nbytes / 100  # nothing but per-slot arrays
    assert per_slot <= 7200
    assert per_slot * 3_000_000 <= 22e9
    # with prioritized replay: two float64 trees, each a little over one
    # float per slot with fan-out 32 (the leaves, then 1/32 of them, ...)
    tree = SumTree(3_000_000)
    assert 3_000_000 * 2 * 8 < tree.nbytes < 3_000_000 * 2 * 8 * 1.04
    assert per_slot * 3_000_000 + tree.nbytes <= 22e9


def test_state_dict_round_trip_through_torch_weights_only():
    trans = rollout(50, seed=4)
    buf = PrioritizedReplay(
        FrameReplay(24, n_step=3, seed=2), 0.5, 0.4, 1.0, 100
    )
    for tr in trans[:30]:
        buf.add(*tr)
    valid = np.flatnonzero(buf.valid_mask())
    buf.update_priorities(valid, np.arange(valid.size) / 3.0)
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    state = torch.load(f, weights_only=True)
    copy = PrioritizedReplay(FrameReplay(24, n_step=3), 0.5, 0.4, 1.0, 100)
    copy.load_state_dict(state)
    for tr in trans[30:]:  # continuing the episode is checked too
        buf.add(*tr)
        copy.add(*tr)
    a, b = buf.sample(8, 10), copy.sample(8, 10)
    assert np.array_equal(a.indices, b.indices)
    assert torch.equal(a.obs, b.obs) and torch.equal(a.next_obs, b.next_obs)
    assert torch.equal(a.weights, b.weights)
    with pytest.raises(RLTeachError, match="stack"):
        FrameReplay(24, stack=3, n_step=3).load_state_dict(state["storage"])
