"""tsopt.non_dominated, the Pareto filter of multi-criteria studies (experiments/pendulum/pareto.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import tsopt


def test_known_front_with_duplicates_and_dominated_ties():
    P = np.array([
        [1.0, 5.0],  # 0: front (best psi_1)
        [2.0, 3.0],  # 1: front
        [2.0, 3.0],  # 2: a duplicate of 1: the first one is kept
        [2.0, 4.0],  # 3: ties 1 in psi_1, worse in psi_2: dominated
        [3.0, 3.0],  # 4: ties 1 in psi_2, worse in psi_1: dominated
        [4.0, 1.0],  # 5: front (best psi_2)
        [5.0, 1.0],  # 6: ties 5 in psi_2: dominated
        [3.0, 2.0],  # 7: front (between 1 and 5)
        [0.5, np.nan],  # 8: failed: never kept
        [np.inf, 0.0],  # 9: failed: never kept, dominates nothing
    ])
    mask = tsopt.non_dominated(P)
    assert mask.dtype == bool and mask.shape == (len(P),)
    assert np.flatnonzero(mask).tolist() == [0, 1, 5, 7]


def test_order_does_not_matter_but_the_first_duplicate_is_kept():
    P = np.array([[3.0, 1.0], [1.0, 3.0], [2.0, 2.0], [1.0, 3.0], [2.5, 2.5]])
    assert np.flatnonzero(tsopt.non_dominated(P)).tolist() == [0, 1, 2]
    assert np.flatnonzero(tsopt.non_dominated(P[::-1])).tolist() == [1, 2, 4]  # now row 1 is the first of the two (1, 3)


def test_three_criteria_against_the_definition():
    rng = np.random.default_rng(3)
    P = rng.integers(0, 4, size=(60, 3)).astype(float)  # many ties and duplicates
    mask = tsopt.non_dominated(P)
    for i, j in itertools.permutations(range(len(P)), 2):
        if mask[i] and mask[j]:  # no kept point dominates or repeats another
            assert not np.all(P[j] <= P[i]), (i, j)
    for i in np.flatnonzero(~mask):  # every dropped point is dominated by, or repeats, a kept one
        assert np.any(np.all(P[mask] <= P[i], axis=-1)), i
    assert len({tuple(p) for p in P[mask]}) == mask.sum()


def test_single_criterion_keeps_the_first_minimum():
    assert np.flatnonzero(tsopt.non_dominated([[2.0], [1.0], [1.0], [3.0]])).tolist() == [1]


def test_empty_and_bad_shapes():
    assert tsopt.non_dominated(np.zeros((0, 2))).shape == (0,)
    assert not tsopt.non_dominated([[np.nan, 1.0]]).any()
    with pytest.raises(ValueError, match=r"\(B, m\).*shape \(3,\)"):
        tsopt.non_dominated([1.0, 2.0, 3.0])
