"""UniformReplay: ring storage, sampleable slots, n-step batches."""

import io

import numpy as np
import pytest
import torch

from rlteach.errors import RLTeachError
from rlteach.replay import UniformReplay
from tests.stats import chi_square, chi_square_critical


def make(capacity=16, n_step=1, gamma=0.9, obs_dim=3, seed=0, **kw):
    return UniformReplay(
        capacity,
        obs_shape=(obs_dim,),
        obs_dtype=kw.get("obs_dtype", np.float32),
        action_shape=(),
        action_dtype=np.int64,
        n_step=n_step,
        gamma=gamma,
        seed=seed,
    )


def stream(n_transitions, seed=0, obs_dim=3):
    """Transitions of consecutive episodes of random lengths.

    Each state is a distinct vector (its global time in every entry);
    episodes end by termination or truncation at random.
    """
    rng = np.random.default_rng(seed)
    out, t, state = [], 0, 0.0
    while len(out) < n_transitions:
        length = int(rng.integers(1, 7))
        ends_by_termination = bool(rng.integers(2))
        for step in range(length):
            last = step == length - 1
            out.append(
                dict(
                    obs=np.full(obs_dim, state, np.float32),
                    action=int(rng.integers(4)),
                    reward=float(rng.normal()),
                    next_obs=np.full(obs_dim, state + 1, np.float32),
                    terminated=last and ends_by_termination,
                    truncated=last and not ends_by_termination,
                )
            )
            state += 1
            t += 1
        state += 1000  # the next episode starts from an unrelated state
    return out[:n_transitions]


def naive(trans, t, n, gamma):
    """n-step target of transition t by a plain loop (None if pending)."""
    total, k = 0.0, 0
    for j in range(n):
        if t + j >= len(trans):
            return None
        tr = trans[t + j]
        total += gamma**j * tr["reward"]
        k = j + 1
        if tr["terminated"] or tr["truncated"]:
            done = float(tr["terminated"])
            return total, trans[t + j]["next_obs"], done, gamma**k * (1 - done)
    return total, trans[t + k - 1]["next_obs"], 0.0, gamma**k


def test_add_and_sample_shapes_and_dtypes():
    buf = make(capacity=8)
    for tr in stream(5):
        buf.add(**tr)
    assert len(buf) == 5
    b = buf.sample(6)
    assert b.obs.shape == (6, 3) and b.obs.dtype == torch.float32
    assert b.next_obs.shape == (6, 3)
    assert b.action.shape == (6,) and b.action.dtype == torch.int64
    for t in (b.reward, b.done, b.discount, b.weights):
        assert t.shape == (6,) and t.dtype == torch.float32
    assert b.indices.dtype == np.int64 and len(b) == 6
    assert torch.equal(b.weights, torch.ones(6))


def test_uint8_observations_stay_uint8():
    buf = UniformReplay(4, (2, 2), np.uint8, (), np.int64)
    buf.add(np.ones((2, 2), np.uint8), 0, 1.0, np.zeros((2, 2)), True, False)
    assert buf.sample(2).obs.dtype == torch.uint8


def test_one_step_hand_case():
    buf = make(capacity=4, gamma=0.5)
    buf.add([1, 1, 1], 2, 3.0, [2, 2, 2], False, False)
    buf.add([2, 2, 2], 1, -1.0, [3, 3, 3], True, False)
    b = buf.gather([0, 1])
    assert b.obs.tolist() == [[1, 1, 1], [2, 2, 2]]
    assert b.next_obs.tolist() == [[2, 2, 2], [3, 3, 3]]
    assert b.action.tolist() == [2, 1]
    assert b.reward.tolist() == [3.0, -1.0]
    assert b.done.tolist() == [0.0, 1.0]
    assert b.discount.tolist() == [0.5, 0.0]


def test_newest_slots_of_a_running_episode_are_not_sampleable():
    buf = make(capacity=10, n_step=3)
    trans = [
        dict(
            obs=[t] * 3,
            action=0,
            reward=1.0,
            next_obs=[t + 1] * 3,
            terminated=False,
            truncated=False,
        )
        for t in range(5)
    ]
    for tr in trans:
        buf.add(**tr)
    assert buf.valid_mask().tolist() == [True] * 3 + [False] * 7
    assert not buf.can_sample(3) and buf.can_sample(2)
    with pytest.raises(RLTeachError, match="cannot be sampled"):
        buf.gather([3])
    # ending the episode completes every window
    buf.add([5] * 3, 0, 1.0, [6] * 3, False, True)
    assert buf.valid_mask().tolist() == [True] * 6 + [False] * 4
    b = buf.gather([4, 5])
    assert b.discount.tolist() == pytest.approx([0.81, 0.9])
    assert b.next_obs[:, 0].tolist() == [6.0, 6.0]


def test_eq_nstep_return_truncated_window_bootstraps_from_final_state():
    buf = make(capacity=10, n_step=3, gamma=0.5)
    buf.add([0] * 3, 0, 1.0, [1] * 3, False, False)
    buf.add([1] * 3, 0, 2.0, [9] * 3, False, True)  # time limit
    b = buf.gather([0])
    assert b.reward.item() == pytest.approx(1 + 0.5 * 2)
    assert b.discount.item() == pytest.approx(0.25)  # gamma^k, k = 2
    assert b.done.item() == 0.0
    assert b.next_obs.tolist() == [[9, 9, 9]]  # the truncated state


@pytest.mark.parametrize("n_step", [1, 3])
@pytest.mark.parametrize("capacity", [7, 64])
def test_eq_nstep_return_every_slot_matches_naive_stream(n_step, capacity):
    gamma = 0.9
    buf = make(capacity=capacity, n_step=n_step, gamma=gamma)
    trans = stream(40, seed=capacity + n_step)
    for t, tr in enumerate(trans):
        slot = buf.add(**tr)
        assert slot == t % capacity
        # compare the whole buffer after every add (wrap-around included)
        live = range(max(0, t + 1 - capacity), t + 1)
        expected = np.zeros(capacity, bool)
        for u in live:
            expected[u % capacity] = (
                naive(trans[: t + 1], u, n_step, gamma) is not None
            )
        assert buf.valid_mask().tolist() == expected.tolist()
    valid = np.flatnonzero(buf.valid_mask())
    b = buf.gather(valid)
    owner = {u % capacity: u for u in range(len(trans) - capacity, len(trans))}
    for row, slot in enumerate(valid):
        u = owner[slot]
        ret, nxt, done, disc = naive(trans, u, n_step, gamma)
        assert b.obs[row].tolist() == trans[u]["obs"].tolist()
        assert b.action[row].item() == trans[u]["action"]
        assert b.reward[row].item() == pytest.approx(ret, rel=1e-5, abs=1e-5)
        assert b.next_obs[row].tolist() == nxt.tolist()
        assert b.done[row].item() == done
        assert b.discount[row].item() == pytest.approx(disc, rel=1e-6)


def test_sample_is_uniform_over_sampleable_slots():
    buf = make(capacity=12, n_step=2, seed=3)
    for tr in stream(30, seed=5):
        buf.add(**tr)
    valid = buf.valid_mask()
    counts = np.zeros(12)
    for _ in range(40):
        np.add.at(counts, buf.sample(256).indices, 1)
    assert counts[~valid].sum() == 0
    k = int(valid.sum())
    expected = np.full(k, counts.sum() / k)
    assert chi_square(counts[valid], expected) < chi_square_critical(k - 1)


def test_sample_errors():
    buf = make(capacity=4, n_step=3)
    with pytest.raises(RLTeachError, match="empty"):
        buf.sample(2)
    buf.add([0] * 3, 0, 0.0, [1] * 3, False, False)
    with pytest.raises(RLTeachError, match="no transition can be sampled"):
        buf.sample(2)
    with pytest.raises(RLTeachError, match="batch_size"):
        buf.sample(0)


def test_add_checks_shapes_and_continuity():
    buf = make(capacity=4, n_step=2)
    with pytest.raises(RLTeachError, match="shapes"):
        buf.add([0, 0], 0, 0.0, [1, 1], False, False)
    buf.add([0] * 3, 0, 0.0, [1] * 3, False, False)
    with pytest.raises(RLTeachError, match="does not continue"):
        buf.add([5] * 3, 0, 0.0, [6] * 3, False, False)
    buf.add([1] * 3, 0, 0.0, [2] * 3, True, False)
    buf.add([7] * 3, 0, 0.0, [8] * 3, False, False)  # new episode: fine


def test_constructor_errors():
    with pytest.raises(RLTeachError, match="capacity"):
        make(capacity=1)
    with pytest.raises(RLTeachError, match="n_step"):
        make(n_step=0)
    with pytest.raises(RLTeachError, match="gamma"):
        make(gamma=1.5)


def test_nbytes_counts_every_array():
    buf = make(capacity=100, obs_dim=5)
    # obs + next_obs (2 * 5 float32), action int64, reward f32, 2 flags
    assert buf.nbytes == 100 * (2 * 5 * 4 + 8 + 4 + 2)


def test_state_dict_round_trip_through_torch_weights_only():
    buf = make(capacity=9, n_step=3, seed=11)
    trans = stream(25, seed=2)
    for tr in trans[:20]:
        buf.add(**tr)
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    state = torch.load(f, weights_only=True)
    copy = make(capacity=9, n_step=3, seed=99)
    copy.load_state_dict(state)
    assert len(copy) == len(buf)
    assert copy.valid_mask().tolist() == buf.valid_mask().tolist()
    for tr in trans[20:]:
        buf.add(**tr)
        copy.add(**tr)
    a, b = buf.sample(16), copy.sample(16)
    assert np.array_equal(a.indices, b.indices)
    assert torch.equal(a.obs, b.obs) and torch.equal(a.reward, b.reward)
    with pytest.raises(RLTeachError, match="n_step"):
        make(capacity=9, n_step=2).load_state_dict(state)


def test_sample_with_few_sampleable_slots_returns_only_those():
    # 8 steps of a running episode with n = 8: only slot 0 is final, so
    # most draws are redrawn and some fall back to the explicit pool
    buf = make(capacity=32, n_step=8)
    for t in range(8):
        buf.add([t] * 3, 0, 1.0, [t + 1] * 3, False, False)
    assert np.flatnonzero(buf.valid_mask()).tolist() == [0]
    assert set(buf.sample(256).indices.tolist()) == {0}


def test_batch_to_moves_tensors_and_keeps_indices():
    buf = make(capacity=4)
    buf.add([0] * 3, 1, 1.0, [1] * 3, True, False)
    b = buf.sample(2).to("cpu")
    assert b.obs.device.type == "cpu" and isinstance(b.indices, np.ndarray)
    assert len(b) == 2
