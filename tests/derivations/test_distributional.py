"""Tests of rlteach.distributional: the C51 support and projection."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlteach.distributional import categorical_projection, support
from rlteach.errors import RLTeachError

SETTINGS = settings(max_examples=50, deadline=None)


def _project(p, r, d, discount, z):
    """Shorthand for a single transition given as Python lists."""
    return categorical_projection(
        torch.tensor([p]),
        torch.tensor([float(r)]),
        torch.tensor([float(d)]),
        discount,
        torch.tensor(z),
    )[0]


def _naive_projection(next_probs, rewards, dones, discounts, z):
    """Bellemare et al. (2017), Algorithm 1, one sample and atom at a time."""
    z = z.tolist()
    n, v_min, v_max = len(z), z[0], z[-1]
    dz = (v_max - v_min) / (n - 1)
    out = []
    for i in range(next_probs.shape[0]):
        m = [0.0] * n
        for j in range(n):
            p = next_probs[i, j].item()
            g = discounts[i].item() * (1.0 - dones[i].item())
            tz = min(max(rewards[i].item() + g * z[j], v_min), v_max)
            b = min(max((tz - v_min) / dz, 0.0), n - 1.0)
            lo, hi = math.floor(b), math.ceil(b)
            if lo == hi:
                m[lo] += p
            else:
                m[lo] += p * (hi - b)
                m[hi] += p * (b - lo)
        out.append(m)
    return torch.tensor(out)


def _random_case(seed, batch, n_atoms, reward_scale=5.0):
    g = torch.Generator().manual_seed(seed)
    logits = 2 * torch.randn(batch, n_atoms, generator=g)
    probs = torch.softmax(logits, dim=1)
    rewards = reward_scale * torch.randn(batch, generator=g)
    dones = (torch.rand(batch, generator=g) < 0.3).float()
    discounts = torch.rand(batch, generator=g)
    return probs, rewards, dones, discounts


# ----------------------------------------------------------------- support


def test_eq_c51_projection_support_matches_definition():
    z = support(-10.0, 10.0, 51)
    assert z.shape == (51,) and z.dtype == torch.float32
    assert z[0].item() == -10.0 and z[-1].item() == 10.0
    expected = torch.tensor([-10.0 + 0.4 * i for i in range(51)])
    torch.testing.assert_close(z, expected)
    torch.testing.assert_close(z.diff(), torch.full((50,), 0.4))


@pytest.mark.parametrize(
    ("v_min", "v_max", "n_atoms", "field"),
    [
        (1.0, 1.0, 51, "v_min"),
        (2.0, -2.0, 51, "v_min"),
        (float("-inf"), 1.0, 51, "v_min"),
        (-1.0, 1.0, 1, "n_atoms"),
        (-1.0, 1.0, 5.0, "n_atoms"),
    ],
)
def test_eq_c51_projection_support_rejects_bad_hyperparameters(
    v_min, v_max, n_atoms, field
):
    with pytest.raises(RLTeachError, match=field):
        support(v_min, v_max, n_atoms)


# -------------------------------------------------------------- hand cases


def test_eq_c51_projection_hand_case_three_atoms():
    # z = (0, 2, 4), r = 1, gamma = 0.5: Tz = (1, 2, 3), b = (0.5, 1, 1.5).
    m = _project([0.2, 0.5, 0.3], 1.0, 0.0, 0.5, [0.0, 2.0, 4.0])
    torch.testing.assert_close(m, torch.tensor([0.1, 0.75, 0.15]))


def test_eq_c51_projection_hand_case_four_atoms():
    # z = (0, 1, 2, 3), r = 0.5, gamma = 0.9: Tz = (0.5, 1.4, 2.3, 3.2),
    # the last clipped to 3; masses split 0.5/0.5, 0.6/0.4, 0.7/0.3, 1.
    m = _project([0.25] * 4, 0.5, 0.0, 0.9, [0.0, 1.0, 2.0, 3.0])
    torch.testing.assert_close(m, torch.tensor([0.125, 0.275, 0.275, 0.325]))


def test_eq_c51_projection_mass_on_atoms_is_kept():
    # Every Tz lands exactly on an atom (l == u): the mass must stay whole.
    z = [-2.0, -1.0, 0.0, 1.0, 2.0]
    p = [0.1, 0.2, 0.3, 0.3, 0.1]
    torch.testing.assert_close(_project(p, 0.0, 0.0, 1.0, z), torch.tensor(p))
    shifted = _project(p, 1.0, 0.0, 1.0, z)  # top atom clipped onto 2
    torch.testing.assert_close(
        shifted, torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    )


def test_eq_c51_projection_clips_at_both_ends():
    z = [-2.0, -1.0, 0.0, 1.0, 2.0]
    p = [0.1, 0.2, 0.3, 0.3, 0.1]
    high = _project(p, 100.0, 0.0, 0.99, z)
    low = _project(p, -100.0, 0.0, 0.99, z)
    torch.testing.assert_close(high, torch.tensor([0.0, 0, 0, 0, 1]))
    torch.testing.assert_close(low, torch.tensor([1.0, 0, 0, 0, 0]))


def test_eq_c51_projection_terminal_collapses_onto_reward():
    z = [-2.0, -1.0, 0.0, 1.0, 2.0]
    for p in ([0.1, 0.2, 0.3, 0.3, 0.1], [1.0, 0.0, 0.0, 0.0, 0.0]):
        on_r = _project(p, 0.25, 1.0, 0.99, z)
        torch.testing.assert_close(on_r, torch.tensor([0, 0, 0.75, 0.25, 0]))
        clipped = _project(p, 7.0, 1.0, 0.99, z)
        torch.testing.assert_close(clipped, torch.tensor([0.0, 0, 0, 0, 1]))


@pytest.mark.parametrize(
    ("v_min", "v_max", "n_atoms"), [(-10.0, 10.0, 51), (-1.0, 1.0, 62)]
)
def test_eq_c51_projection_top_atom_with_rounding(v_min, v_max, n_atoms):
    # Tz = v_max for every atom. In float32, (v_max - v_min) / dz is
    # 61.000004 for 62 atoms on [-1, 1]: b must not round past index N-1.
    z = support(v_min, v_max, n_atoms)
    p = torch.softmax(torch.randn(3, n_atoms), dim=1)
    m = categorical_projection(
        p, torch.full((3,), v_max), torch.zeros(3), 0.0, z
    )
    torch.testing.assert_close(m[:, -1], torch.ones(3))
    torch.testing.assert_close(m[:, :-1], torch.zeros(3, n_atoms - 1))


# ------------------------------------------------- naive loop, invariants


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 8),
    n_atoms=st.integers(2, 21),
)
def test_eq_c51_projection_matches_naive_loop(seed, batch, n_atoms):
    probs, rewards, dones, discounts = _random_case(seed, batch, n_atoms)
    z = support(-4.0, 6.0, n_atoms)
    m = categorical_projection(probs, rewards, dones, discounts, z)
    expected = _naive_projection(probs, rewards, dones, discounts, z)
    torch.testing.assert_close(m, expected, rtol=1e-5, atol=1e-6)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 16),
    n_atoms=st.integers(2, 51),
    v_min=st.floats(-20.0, 0.0),
    width=st.floats(0.5, 40.0),
)
def test_eq_c51_projection_mass_conservation(
    seed, batch, n_atoms, v_min, width
):
    probs, rewards, dones, discounts = _random_case(seed, batch, n_atoms, 20.0)
    z = support(v_min, v_min + width, n_atoms)
    m = categorical_projection(probs, rewards, dones, discounts, z)
    assert m.shape == (batch, n_atoms)
    assert (m >= 0).all()
    torch.testing.assert_close(m.sum(dim=1), torch.ones(batch))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 16))
def test_eq_c51_projection_preserves_mean_inside_support(seed, batch):
    # With no clipping, the projection onto an evenly spaced support keeps
    # the mean: E_m[z] = r + gamma (1 - d) E_p[z].
    probs, rewards, dones, discounts = _random_case(seed, batch, 51, 1.0)
    rewards = rewards.clamp(-5.0, 5.0)
    discounts = 0.5 * discounts  # |r + gamma z| <= 5 + 0.5 * 10
    z = support(-10.0, 10.0, 51)
    m = categorical_projection(probs, rewards, dones, discounts, z)
    mean_next = (probs * z).sum(dim=1)
    expected = rewards + discounts * (1 - dones) * mean_next
    torch.testing.assert_close((m * z).sum(dim=1), expected, atol=1e-5, rtol=0)


def test_eq_c51_projection_float_discount_equals_tensor_discount():
    probs, rewards, dones, _ = _random_case(4, 6, 11)
    z = support(-3.0, 3.0, 11)
    a = categorical_projection(probs, rewards, dones, 0.9, z)
    b = categorical_projection(probs, rewards, dones, torch.full((6,), 0.9), z)
    torch.testing.assert_close(a, b)


def test_eq_c51_projection_bool_dones_equal_float_dones():
    probs, rewards, dones, discounts = _random_case(5, 6, 11)
    z = support(-3.0, 3.0, 11)
    a = categorical_projection(probs, rewards, dones.bool(), discounts, z)
    b = categorical_projection(probs, rewards, dones, discounts, z)
    torch.testing.assert_close(a, b)


def test_eq_c51_projection_truncation_keeps_bootstrap():
    # A truncated transition is passed with done = 0: its target stays the
    # shifted next distribution, not a point mass on r.
    z = [-2.0, -1.0, 0.0, 1.0, 2.0]
    p = [0.0, 0.0, 0.0, 0.0, 1.0]
    kept = _project(p, 0.0, 0.0, 0.5, z)
    torch.testing.assert_close(kept, torch.tensor([0.0, 0, 0, 1, 0]))


def test_eq_c51_projection_rejects_bad_input():
    z = support(-1.0, 1.0, 3)
    p = torch.full((2, 3), 1 / 3)
    r, d = torch.zeros(2), torch.zeros(2)
    with pytest.raises(RLTeachError, match="discounts"):
        categorical_projection(p, r, d, 1.5, z)
    with pytest.raises(RLTeachError, match="next_probs"):
        categorical_projection(torch.full((2, 4), 0.25), r, d, 0.9, z)
    with pytest.raises(RLTeachError, match="rewards"):
        categorical_projection(p, torch.zeros(2, 1), d, 0.9, z)
    with pytest.raises(RLTeachError, match="support"):
        categorical_projection(p, r, d, 0.9, z.view(1, 3))


@pytest.mark.parametrize(
    "atoms",
    [
        [1.0, 0.0, -1.0],  # decreasing
        [-1.0, 0.5, 1.0],  # uneven
        [0.0, 0.0, 0.0],  # not increasing
        [-1.0, float("nan"), 1.0],
    ],
    ids=["decreasing", "uneven", "flat", "nan"],
)
def test_eq_c51_projection_rejects_bad_support(atoms):
    p = torch.full((2, 3), 1 / 3)
    r, d = torch.zeros(2), torch.zeros(2)
    with pytest.raises(RLTeachError, match="evenly spaced"):
        categorical_projection(p, r, d, 0.9, torch.tensor(atoms))


def test_eq_c51_projection_rechecks_a_support_changed_in_place():
    z = support(-1.0, 1.0, 3)
    p = torch.full((2, 3), 1 / 3)
    r, d = torch.zeros(2), torch.zeros(2)
    categorical_projection(p, r, d, 0.9, z)  # valid: remembered
    z[1] = 0.5
    with pytest.raises(RLTeachError, match="evenly spaced"):
        categorical_projection(p, r, d, 0.9, z)
