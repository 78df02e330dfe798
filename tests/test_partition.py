"""encoding.model.partition: the product measure and the set-theoretic partition against their definitions."""
from __future__ import annotations

import numpy as np
import pytest

from encoding.model.partition import product_partition, r2, set_partition, split_r2

# float64 sums of <= 200 terms of size <= 10: rounding below 1e-12
TOL = 1e-12


def test_split_r2_is_the_product_measure_and_sums_to_the_joint_r2():
    rng = np.random.default_rng(0)
    y = rng.standard_normal((200, 5)) + 3.0
    parts = rng.standard_normal((3, 200, 5)) * 0.5 + y[None] / 3 + 1.0  # offsets: centring removes them
    got = split_r2(y, parts)
    yc, pc = y - y.mean(0), parts - parts.mean(1, keepdims=True)
    for i in range(3):  # the definition, term by term (himalaya.scoring.r2_score_split on centred data)
        want = (2 * (yc * pc[i]).sum(0) - sum((pc[i] * pc[j]).sum(0) for j in range(3))) / (yc * yc).sum(0)
        np.testing.assert_allclose(got[i], want, rtol=0, atol=TOL)
    joint = 1 - ((yc - pc.sum(0)) ** 2).sum(0) / (yc * yc).sum(0)
    np.testing.assert_allclose(got.sum(0), joint, rtol=0, atol=TOL)
    np.testing.assert_allclose(r2(y, parts.sum(0)), joint, rtol=0, atol=TOL)
    part = product_partition(["a", "b", "c"], y, parts)
    np.testing.assert_allclose(part.shared, 0, atol=TOL)
    with pytest.raises(ValueError, match="split_pred"):
        split_r2(y, parts[:, :10])


def test_uncorrelated_parts_give_each_space_its_own_variance():
    """y = a + b + e with a, b, e mutually orthogonal; predictions a and b: R2_a = |a|^2 / |y|^2."""
    rng = np.random.default_rng(1)
    Q = np.linalg.qr(rng.standard_normal((100, 3)) - 0)[0]
    Q -= Q.mean(0)
    Q = np.linalg.qr(Q)[0]  # orthonormal and (nearly) centred: re-orthonormalise after centring
    Q -= Q.mean(0)
    a, b, e = 2.0 * Q[:, :1], 1.0 * Q[:, 1:2], 0.5 * Q[:, 2:3]
    y = a + b + e
    got = split_r2(y, np.stack([a, b]))
    yy = (y * y).sum()
    # centred Q columns are orthogonal to ~1e-17; the identities hold to that
    np.testing.assert_allclose(got[:, 0], [(a * a).sum() / yy + (2 * (a * e).sum() - 2 * (a * b).sum() + (a * b).sum()) / yy,
                                           (b * b).sum() / yy + (2 * (b * e).sum() - (a * b).sum()) / yy], atol=1e-9)
    np.testing.assert_allclose(got[:, 0], [4 / 5.25, 1 / 5.25], atol=1e-9)


def test_set_partition_two_spaces_and_negative_estimates_kept():
    rA, rB, rAB = np.array([0.3, 0.5, 0.3]), np.array([0.2, 0.1, 0.25]), np.array([0.4, 0.5, 0.22])
    part = set_partition(["A", "B"], {frozenset("A"): rA, frozenset("B"): rB, frozenset("AB"): rAB})
    np.testing.assert_allclose(part.unique, [rAB - rB, rAB - rA], rtol=0, atol=0)
    np.testing.assert_allclose(part.shared, rA + rB - rAB, rtol=0, atol=1e-15)  # the Venn intersection
    np.testing.assert_allclose(part.unique.sum(0) + part.shared, rAB, rtol=0, atol=1e-15)
    # voxel 2: the joint model is worse than A alone, so B's unique variance is negative: reported as is
    assert part.unique[1, 2] < 0 and part.n_negative["unique:B"] == 1
    with pytest.raises(ValueError, match="sub-models"):
        set_partition(["A", "B"], {frozenset("AB"): rAB})


def test_redundant_spaces_product_halves_what_set_calls_shared():
    """Two spaces that predict the same thing: the set partition calls it all shared, the product measure
    gives each half (the relationship documented in encoding.model.partition)."""
    rng = np.random.default_rng(2)
    h = rng.standard_normal((150, 4))
    y = h + rng.standard_normal((150, 4))
    parts = np.stack([h / 2, h / 2])  # the joint model's parts
    prod = product_partition(["A", "B"], y, parts)
    r_one = r2(y, h)  # either space alone predicts h
    sets = set_partition(["A", "B"], {frozenset("A"): r_one, frozenset("B"): r_one, frozenset("AB"): r2(y, h)})
    np.testing.assert_allclose(sets.unique, 0, atol=TOL)
    np.testing.assert_allclose(sets.shared, r_one, atol=TOL)
    np.testing.assert_allclose(prod.unique, np.stack([r_one, r_one]) / 2, atol=TOL)
