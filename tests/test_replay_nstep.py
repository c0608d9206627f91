"""n-step windows at sample time: lengths, head, padding, discounts."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlteach.replay.nstep import nstep_targets, nstep_window, ring_age


def ring(rewards, terminated, truncated):
    return (
        np.asarray(rewards, np.float32),
        np.asarray(terminated, np.bool_),
        np.asarray(truncated, np.bool_),
    )


def test_eq_nstep_return_window_full_length_hand_case():
    r, te, tr = ring([1, 2, 3, 4, 5, 6], [0] * 6, [0] * 6)
    idx = np.array([0, 2])
    w = nstep_window(idx, ring_age(idx, 5, 6), r, te, tr, 3, lookahead=0)
    assert w.length.tolist() == [3, 3]
    assert w.complete.tolist() == [True, True]
    assert w.last.tolist() == [2, 4]
    ret, disc, done = nstep_targets(w, 0.5)
    np.testing.assert_allclose(ret.numpy(), [2.75, 6.25], rtol=1e-6)
    np.testing.assert_allclose(disc.numpy(), [0.125, 0.125], rtol=1e-6)
    assert done.tolist() == [0.0, 0.0]


def test_eq_nstep_return_window_termination_zeroes_discount():
    r, te, tr = ring([1, 2, 3, 4, 5], [0, 1, 0, 0, 0], [0] * 5)
    idx = np.array([0, 1])
    w = nstep_window(idx, ring_age(idx, 4, 5), r, te, tr, 3, lookahead=0)
    assert w.length.tolist() == [2, 1]
    # rewards after the end are padded with zeros, never the next episode
    assert w.rewards.tolist() == [[1, 2, 0], [2, 0, 0]]
    assert w.dones.tolist() == [[0, 1, 0], [1, 0, 0]]
    ret, disc, done = nstep_targets(w, 0.9)
    np.testing.assert_allclose(ret.numpy(), [1 + 0.9 * 2, 2.0], rtol=1e-6)
    assert disc.tolist() == [0.0, 0.0]
    assert done.tolist() == [1.0, 1.0]


def test_eq_nstep_return_window_truncation_bootstraps_with_gamma_k():
    # a time limit at the second step: k = 2, discount gamma^2, done 0
    r, te, tr = ring([1, 2, 3, 4, 5], [0] * 5, [0, 1, 0, 0, 0])
    idx = np.array([0])
    w = nstep_window(idx, ring_age(idx, 4, 5), r, te, tr, 3, lookahead=0)
    assert w.length.tolist() == [2]
    assert w.last.tolist() == [1]
    ret, disc, done = nstep_targets(w, 0.9)
    np.testing.assert_allclose(ret.numpy(), [1 + 0.9 * 2], rtol=1e-6)
    np.testing.assert_allclose(disc.numpy(), [0.81], rtol=1e-6)
    assert done.tolist() == [0.0]


def test_eq_nstep_return_window_both_flags_counts_as_terminated():
    r, te, tr = ring([1, 2, 3], [0, 1, 0], [0, 1, 0])
    idx = np.array([0])
    w = nstep_window(idx, ring_age(idx, 2, 3), r, te, tr, 3, lookahead=0)
    _, disc, done = nstep_targets(w, 0.9)
    assert disc.tolist() == [0.0] and done.tolist() == [1.0]


def test_eq_nstep_return_window_never_crosses_write_head():
    # capacity 6, newest slot 1: slots 2.. are older data from a past lap
    r, te, tr = ring([1, 2, 3, 4, 5, 6], [0, 0, 1, 0, 0, 0], [0] * 6)
    idx = np.array([0, 1, 4, 5])
    ages = ring_age(idx, 1, 6)
    assert ages.tolist() == [1, 0, 3, 2]
    w = nstep_window(idx, ages, r, te, tr, 3, lookahead=0)
    # slot 0 and 1: not enough newer steps; the old end at slot 2 is
    # beyond the head and must not be used
    assert w.complete.tolist() == [False, False, True, True]
    assert w.length.tolist()[2:] == [3, 3]
    assert w.last.tolist()[2:] == [0, 1]  # wraps around the ring


def test_eq_nstep_return_window_lookahead_needs_next_slot():
    r, te, tr = ring([1, 2, 3, 4], [0] * 4, [0, 0, 0, 0])
    idx = np.array([1, 2, 3])
    ages = ring_age(idx, 3, 4)
    w0 = nstep_window(idx, ages, r, te, tr, 1, lookahead=0)
    w1 = nstep_window(idx, ages, r, te, tr, 1, lookahead=1)
    assert w0.complete.tolist() == [True, True, True]
    assert w1.complete.tolist() == [True, True, False]


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 5),
    gamma=st.floats(0.0, 1.0),
    flags=st.lists(st.integers(0, 5), min_size=8, max_size=8),
    newest=st.integers(0, 7),
    lookahead=st.integers(0, 1),
)
def test_eq_nstep_return_window_matches_naive_loop(
    n, gamma, flags, newest, lookahead
):
    c = 8
    rng = np.random.default_rng(len(flags) + n)
    reward = rng.normal(size=c).astype(np.float32)
    term = np.array([f == 0 for f in flags])
    trunc = np.array([f == 1 for f in flags])
    idx = np.arange(c)
    ages = ring_age(idx, newest, c)
    w = nstep_window(idx, ages, reward, term, trunc, n, lookahead)
    ret, disc, done = nstep_targets(w, gamma)
    for i in range(c):
        total, k, d, ended = 0.0, 0, 0.0, False
        for j in range(n):
            if j > ages[i] - lookahead:
                break
            s = (i + j) % c
            total += gamma**j * float(reward[s])
            k = j + 1
            if term[s] or trunc[s]:
                d, ended = float(term[s]), True
                break
        complete = ended or k == n
        assert bool(w.complete[i]) == complete
        if not complete:
            continue
        assert w.length[i] == k
        assert ret[i].item() == pytest.approx(total, rel=1e-5, abs=1e-5)
        assert done[i].item() == d
        assert disc[i].item() == pytest.approx(gamma**k * (1 - d), rel=1e-6)
