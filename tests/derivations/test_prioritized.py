"""Proportional prioritized replay: priorities, sum tree, IS weights."""

import io

import numpy as np
import pytest
import torch

from rlteach.errors import RLTeachError
from rlteach.replay import (
    FrameReplay,
    PrioritizedReplay,
    SumTree,
    UniformReplay,
    annealed_beta,
    importance_weights,
    priorities,
)
from tests.stats import chi_square, chi_square_critical


def vector_storage(capacity=32, n_step=1, seed=0):
    return UniformReplay(
        capacity, (2,), np.float32, (), np.int64, n_step=n_step, seed=seed
    )


def fill(buf, n, episode_length=None, start=0):
    """n consecutive transitions; states are their global step."""
    for t in range(start, start + n):
        end = episode_length is not None and (t + 1) % episode_length == 0
        buf.add([t, t], t % 3, 1.0, [t + 1, t + 1], end, False)


def naive_descent(leaves, u):
    """Walk a tree built by plain recursion, one value at a time."""

    def total(lo, hi):
        return sum(leaves[lo:hi])

    lo, hi = 0, len(leaves)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        left = total(lo, mid)
        if u >= left and total(mid, hi) > 0:
            u -= left
            lo = mid
        else:
            hi = mid
    return lo


# -- priorities --------------------------------------------------------


def test_eq_per_priority_hand_case():
    d = np.array([0.0, -1.0, 3.0])
    assert priorities(d, 0.5, 1e-6) == pytest.approx(
        [1e-3, (1 + 1e-6) ** 0.5, (3 + 1e-6) ** 0.5]
    )
    assert priorities(d, 2.0, 0.0) == pytest.approx([0.0, 1.0, 9.0])
    assert priorities(d, 0.0, 1e-6).tolist() == [1.0, 1.0, 1.0]


def test_eq_per_priority_sampling_frequency_chi_square():
    buf = PrioritizedReplay(vector_storage(16, seed=1), 0.5, 0.4, 1.0, 10)
    fill(buf, 16)
    td = np.linspace(0.0, 4.0, 16)
    buf.update_priorities(np.arange(16), td)
    counts = np.zeros(16)
    for step in range(100):
        np.add.at(counts, buf.sample(256, step).indices, 1)
    p = (np.abs(td) + 1e-6) ** 0.5
    expected = counts.sum() * p / p.sum()
    assert chi_square(counts, expected) < chi_square_critical(15)
    # the test has power: priorities without the exponent are rejected
    wrong = counts.sum() * (td + 1e-6) / (td + 1e-6).sum()
    assert chi_square(counts, wrong) > chi_square_critical(15, 1e-6)


def test_eq_per_priority_new_transitions_get_the_max_priority():
    buf = PrioritizedReplay(vector_storage(8), 2.0, 0.4, 1.0, 10)
    fill(buf, 3)
    assert buf.tree[np.arange(3)].tolist() == [1.0, 1.0, 1.0]
    buf.update_priorities([0, 1], torch.tensor([3.0, 0.5]))
    p_max = (3.0 + 1e-6) ** 2
    assert buf.max_priority == pytest.approx(p_max)
    fill(buf, 1, start=3)
    assert buf.tree[3] == pytest.approx(p_max)
    # a slot overwritten by the ring restarts at the max priority
    fill(buf, 6, start=4)  # wraps: slots 0 and 1 now hold steps 8 and 9
    assert buf.tree[1] == pytest.approx(p_max)


def test_eq_per_priority_incomplete_windows_get_zero_until_complete():
    buf = PrioritizedReplay(vector_storage(16, n_step=3), 0.5, 0.4, 1.0, 10)
    fill(buf, 5)
    assert buf.tree[np.arange(5)].tolist() == [1, 1, 1, 0, 0]
    buf.update_priorities([0, 1, 2], [5.0, 5.0, 5.0])
    buf.add([5, 5], 0, 0.0, [6, 6], True, False)  # the episode ends
    p_max = (5.0 + 1e-6) ** 0.5
    assert buf.tree[np.arange(6)] == pytest.approx([p_max] * 6)
    for _ in range(20):
        assert np.all(buf.valid_mask()[buf.sample(8, 0).indices])


@pytest.mark.parametrize("make", ["uniform", "frames"])
def test_eq_per_priority_positive_exactly_on_sampleable_slots(make):
    rng = np.random.default_rng(0)
    if make == "uniform":
        storage = vector_storage(13, n_step=3)
    else:
        storage = FrameReplay(13, frame_shape=(2, 2), n_step=3)
    buf = PrioritizedReplay(storage, 0.5, 0.4, 1.0, 10)
    obs, t = None, 0
    for _ in range(120):
        if obs is None:  # episode start
            frame = rng.integers(256, size=(2, 2), dtype=np.uint8)
            obs = np.stack([frame] * 4)
            t = 0
        nxt = np.concatenate(
            [obs[1:], rng.integers(256, size=(1, 2, 2), dtype=np.uint8)]
        )
        t += 1
        end = rng.random() < 0.15
        term, trunc = end and rng.random() < 0.5, False
        trunc = end and not term
        if make == "uniform":
            buf.add(obs[-1, 0], 0, 1.0, nxt[-1, 0], term, trunc)
        else:
            buf.add(obs, 0, 1.0, nxt, term, trunc)
        obs = None if end else nxt
        positive = buf.tree[np.arange(13)] > 0
        assert positive.tolist() == buf.valid_mask().tolist()
        if positive.any():
            b = buf.sample(4, 0)
            buf.update_priorities(b.indices, rng.random(4))


def test_eq_per_priority_stale_indices_are_not_revived():
    buf = PrioritizedReplay(vector_storage(4, n_step=2), 0.5, 0.4, 1.0, 10)
    fill(buf, 3)
    assert buf.tree[2] == 0
    buf.update_priorities([0, 2], [1.0, 1.0])  # slot 2 is incomplete
    assert buf.tree[2] == 0 and buf.tree[0] > 0


def test_eq_per_priority_rejects_nan_td_errors():
    buf = PrioritizedReplay(vector_storage(4), 0.5, 0.4, 1.0, 10)
    fill(buf, 2)
    with pytest.raises(RLTeachError, match="NaN"):
        buf.update_priorities([0, 1], [1.0, float("nan")])
    with pytest.raises(RLTeachError, match="td_errors"):
        buf.update_priorities([0, 1], [1.0])


# -- sum tree ----------------------------------------------------------


@pytest.mark.parametrize("fanout, top", [(2, 1), (3, 1), (4, 4), (32, 4096)])
def test_eq_per_priority_sum_tree_total_and_min_after_random_updates(
    fanout, top
):
    rng = np.random.default_rng(0)
    tree = SumTree(37, fanout=fanout, top=top)
    naive = np.zeros(37)
    for _ in range(50):
        idx = rng.integers(0, 37, size=rng.integers(1, 12))  # duplicates
        p = rng.integers(0, 9, size=idx.size) / 4.0  # exact sums
        p[rng.random(idx.size) < 0.2] = 0.0
        tree.update(idx, p)
        for i, v in zip(idx, p, strict=True):  # the last value wins
            naive[i] = v
        assert tree.total == naive.sum()
        pos = naive[naive > 0]
        assert tree.min == (pos.min() if pos.size else np.inf)
        assert tree[np.arange(37)].tolist() == naive.tolist()
        # every internal node is the sum of its `fanout` children
        for d in range(tree.depth):
            above, below = tree.level(d), tree.level(d + 1)
            sums = below.reshape(-1, fanout).sum(1)  # one per node above
            assert sums.size <= above.size < sums.size + fanout
            assert np.array_equal(above[: sums.size], sums)
            assert not above[sums.size :].any()  # padding stays 0
        assert tree.level(tree.depth)[37:].sum() == 0  # padding stays 0
    assert tree.level(0).size <= top or tree.depth == 0


def test_eq_per_priority_sum_tree_levels_by_fanout():
    # 1,000,000 leaves: 20 levels below the root when binary, 4 at fan-out
    # 32; `top` cuts the levels with few nodes (the search starts there)
    assert SumTree(1_000_000, fanout=2, top=1).depth == 20
    assert SumTree(1_000_000, fanout=32, top=1).depth == 4
    assert SumTree(1_000_000).depth == 2  # top level of 992 nodes
    assert SumTree(1_000_000).level(0).size == 992
    assert SumTree(8, fanout=2, top=1).depth == 3
    assert SumTree(1).depth == 0 and SumTree(1).level(0).size == 1
    with pytest.raises(RLTeachError, match="fanout"):
        SumTree(10, fanout=1)
    with pytest.raises(RLTeachError, match="top"):
        SumTree(10, top=0)
    view = SumTree(10).level(0)
    with pytest.raises(ValueError):
        view[0] = 1.0  # read-only


def test_eq_per_priority_sum_tree_find_rejects_values_outside():
    tree = SumTree(8)
    with pytest.raises(RLTeachError, match="empty sum tree"):
        tree.find([0.0])
    tree.update(np.arange(4), [1.0, 2.0, 0.5, 0.25])  # total 3.75
    assert tree.find([0.0, 3.75]).tolist() == [0, 3]  # both ends allowed
    for bad in (-0.1, 3.76, np.nan, np.inf):
        with pytest.raises(RLTeachError, match=r"\[0, total\]"):
            tree.find([1.0, bad])


def test_eq_per_priority_sum_tree_duplicate_index_keeps_last():
    tree = SumTree(4)
    tree.update([3, 3, 1, 3], [1.0, 5.0, 2.0, 7.0])
    assert tree[np.arange(4)].tolist() == [0.0, 2.0, 0.0, 7.0]
    assert tree.total == 9.0 and tree.min == 2.0


@pytest.mark.parametrize("fanout, top", [(2, 1), (3, 1), (8, 8), (32, 4096)])
def test_eq_per_priority_sum_tree_descent_matches_naive_loop(fanout, top):
    rng = np.random.default_rng(1)
    for capacity in (1, 5, 16, 100, 700):
        tree = SumTree(capacity, fanout=fanout, top=top)
        leaves = rng.integers(0, 6, size=capacity).astype(float)
        leaves[0] = 1.0
        tree.update(np.arange(capacity), leaves)
        u = rng.random(200) * leaves.sum()
        u[:3] = [0.0, leaves.sum(), np.nextafter(leaves.sum(), 0)]
        got = tree.find(u)
        want = [naive_descent(list(leaves), x) for x in u]
        assert got.tolist() == want
        assert np.all(leaves[got] > 0)  # never a zero-priority leaf
        inside = u < leaves.sum()
        cum = np.cumsum(leaves)
        assert np.array_equal(
            got[inside], np.searchsorted(cum, u[inside], side="right")
        )


def test_eq_per_priority_sum_tree_rounding_never_returns_a_zero_leaf():
    # Non-dyadic priorities make the levels' sums round differently from
    # the running sums of the descent; values at and just below the total
    # must still land on a leaf of positive mass.
    rng = np.random.default_rng(7)
    for fanout in (2, 5, 32):
        p = rng.random(3000) / 3.0
        p[rng.random(3000) < 0.5] = 0.0
        p[-40:] = 0.0  # trailing empty slots, as in a buffer not yet full
        tree = SumTree(3000, fanout=fanout, top=16)
        tree.update(np.arange(3000), p)
        total = tree.total
        u = np.concatenate(
            [total - rng.random(500) * 1e-12, [total, total * (1 + 1e-15)]]
        )
        got = tree.find(u)
        assert np.all(p[got] > 0)
        assert got.max() < 3000 - 40


def test_eq_per_priority_sum_tree_sample_is_stratified():
    tree = SumTree(10)
    p = np.arange(1.0, 11.0)
    tree.update(np.arange(10), p)
    cum = np.concatenate([[0.0], np.cumsum(p)])
    for seed in range(5):
        idx = tree.sample(8, np.random.default_rng(seed))
        seg = p.sum() / 8
        for b, i in enumerate(idx):
            # leaf i's interval meets segment b
            assert cum[i] < (b + 1) * seg and cum[i + 1] > b * seg
    with pytest.raises(RLTeachError, match="every priority is 0"):
        SumTree(4).sample(2, np.random.default_rng(0))


def test_eq_per_priority_sum_tree_rejects_bad_input():
    tree = SumTree(4)
    with pytest.raises(RLTeachError, match="finite"):
        tree.update([0], [-1.0])
    with pytest.raises(RLTeachError, match=r"\[0, 4\)"):
        tree.update([4], [1.0])
    with pytest.raises(RLTeachError, match="integers"):
        tree.update([0.5], [1.0])


# -- importance weights ------------------------------------------------


def test_eq_per_weights_hand_case():
    probs = np.array([0.1, 0.2, 0.4])
    w = importance_weights(probs, 0.1, 5, 0.5)
    assert w == pytest.approx([1.0, 0.5**0.5, 0.25**0.5])
    # N cancels in the normalised weights
    assert importance_weights(probs, 0.1, 77, 0.5) == pytest.approx(w)
    assert importance_weights(probs, 0.1, 5, 0.0).tolist() == [1, 1, 1]


def test_eq_per_weights_of_a_sampled_batch_match_the_formula():
    buf = PrioritizedReplay(vector_storage(8, seed=3), 0.5, 0.4, 1.0, 100)
    fill(buf, 8)
    td = np.array([0.5, 1.0, 2.0, 3.0, 0.1, 4.0, 1.5, 2.5])
    buf.update_priorities(np.arange(8), td)
    b = buf.sample(32, step=50)
    beta = 0.4 + 0.6 * 0.5
    p = (td + 1e-6) ** 0.5
    P = p / p.sum()
    w = (8 * P[b.indices]) ** -beta / (8 * P.min()) ** -beta
    np.testing.assert_allclose(b.weights.numpy(), w, rtol=1e-6)
    assert b.weights.max() <= 1.0
    if 4 in b.indices:  # the min-priority item has weight exactly 1
        assert b.weights[b.indices == 4].max().item() == pytest.approx(1.0)


def test_eq_per_weights_beta_schedule():
    assert annealed_beta(0, 0.4, 1.0, 100) == pytest.approx(0.4)
    assert annealed_beta(50, 0.4, 1.0, 100) == pytest.approx(0.7)
    assert annealed_beta(100, 0.4, 1.0, 100) == pytest.approx(1.0)
    assert annealed_beta(10**6, 0.4, 1.0, 100) == pytest.approx(1.0)
    buf = PrioritizedReplay(vector_storage(4), 0.5, 0.4, 1.0, 10)
    assert buf.beta(5) == pytest.approx(0.7)
    late = PrioritizedReplay(
        vector_storage(4), 0.5, 0.4, 1.0, 10, beta_from=20
    )
    assert [late.beta(t) for t in (0, 20, 25, 30, 99)] == pytest.approx(
        [0.4, 0.4, 0.7, 1.0, 1.0]
    )


def test_eq_per_weights_constructor_errors():
    for kwargs, field in (
        (dict(omega=-1.0), "omega"),
        (dict(beta_start=1.5), "beta_start"),
        (dict(beta_steps=0), "beta_steps"),
        (dict(beta_from=-1), "beta_from"),
        (dict(eps=0.0), "eps"),
    ):
        args = dict(omega=0.5, beta_start=0.4, beta_end=1.0, beta_steps=10)
        args.update(kwargs)
        with pytest.raises(RLTeachError, match=field):
            PrioritizedReplay(vector_storage(4), **args)


# -- checkpoints -------------------------------------------------------


def test_prioritized_state_dict_round_trip_through_torch_weights_only():
    buf = PrioritizedReplay(vector_storage(16, 3, seed=5), 0.5, 0.4, 1, 10)
    fill(buf, 20, episode_length=7)
    buf.update_priorities(np.arange(10), np.arange(10) / 2.0)
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    copy = PrioritizedReplay(vector_storage(16, 3), 0.5, 0.4, 1, 10)
    copy.load_state_dict(torch.load(f, weights_only=True))
    assert copy.max_priority == buf.max_priority
    assert copy.tree.total == buf.tree.total
    a, b = buf.sample(8, 3), copy.sample(8, 3)
    assert np.array_equal(a.indices, b.indices)
    assert torch.equal(a.weights, b.weights)
    with pytest.raises(RLTeachError, match="PrioritizedReplay"):
        copy.load_state_dict(vector_storage(16, 3).state_dict())
