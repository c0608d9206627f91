"""Dueling aggregation Q = V + A - mean_a A (label eq-dueling)."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlteach.errors import RLTeachError
from rlteach.nets import dueling_aggregate


def test_eq_dueling_hand_case():
    value = torch.tensor([[1.0], [-2.0]])
    advantage = torch.tensor([[1.0, 2.0, 6.0], [0.0, 0.0, 3.0]])
    # means 3 and 1
    expected = torch.tensor([[-1.0, 0.0, 4.0], [-3.0, -3.0, 0.0]])
    torch.testing.assert_close(dueling_aggregate(value, advantage), expected)


def test_eq_dueling_naive_loop_with_atoms():
    torch.manual_seed(0)
    value = torch.randn(3, 1, 5)
    advantage = torch.randn(3, 4, 5)
    q = dueling_aggregate(value, advantage)
    assert q.shape == (3, 4, 5)
    for b in range(3):
        for a in range(4):
            for i in range(5):
                mean = sum(advantage[b, k, i] for k in range(4)) / 4
                expected = value[b, 0, i] + advantage[b, a, i] - mean
                assert torch.isclose(q[b, a, i], expected, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    batch=st.integers(1, 6),
    actions=st.integers(1, 7),
    atoms=st.one_of(st.none(), st.integers(1, 5)),
    shift=st.floats(-100, 100),
    seed=st.integers(0, 2**16),
)
def test_eq_dueling_invariants(batch, actions, atoms, shift, seed):
    g = torch.Generator().manual_seed(seed)
    tail = () if atoms is None else (atoms,)
    value = torch.randn(batch, 1, *tail, generator=g, dtype=torch.float64)
    advantage = torch.randn(
        batch, actions, *tail, generator=g, dtype=torch.float64
    )
    q = dueling_aggregate(value, advantage)
    assert q.shape == advantage.shape
    # a constant added to A (per state, per atom) does not change Q
    offset = shift + torch.randn(batch, 1, *tail, generator=g).double()
    torch.testing.assert_close(dueling_aggregate(value, advantage + offset), q)
    # the mean over actions recovers V
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), value)


def test_eq_dueling_v_and_a_not_identifiable_without_mean():
    value = torch.tensor([[0.5]])
    advantage = torch.tensor([[1.0, -1.0, 3.0]])
    c = 2.0
    # without the mean, (V + c, A - c) gives the same Q = V + A ...
    torch.testing.assert_close(
        value + advantage, (value + c) + (advantage - c)
    )
    # ... with it, the shifted pair gives a different Q: V is pinned
    assert not torch.allclose(
        dueling_aggregate(value, advantage),
        dueling_aggregate(value + c, advantage - c),
    )


def test_eq_dueling_shape_errors():
    with pytest.raises(RLTeachError, match="value"):
        dueling_aggregate(torch.zeros(2, 2), torch.zeros(2, 3))
    with pytest.raises(RLTeachError, match="advantage"):
        dueling_aggregate(torch.zeros(2, 1), torch.zeros(2, 3, 4))
