"""The training objectives match their formulas."""
import numpy as np
import pytest
import torch
from scipy.special import log_softmax

from features.egomotion.losses import contrastive_loss, egomotion_loss, feature_distance

# The losses cast to float32; the references are float64. Bounds are worst-case (any summation order):
# u = 2**-24 per rounding, gamma(n) = n u / (1 - n u) for a sum of n terms (Higham, Thm 3.1).
U = 2.0 ** -24


def gamma(n: int) -> float:
    return n * U / (1 - n * U)


@pytest.mark.parametrize("margin", [10.0, 100.0])
def test_contrastive_loss_matches_formula(margin):
    rng = np.random.default_rng(0)
    # feature scales chosen so that some far pairs sit inside the margin and some outside
    fa = rng.normal(size=(64, 8, 2, 2)) * margin / 8
    fb = rng.normal(size=(64, 8, 2, 2)) * margin / 8
    close = rng.random(64) < 0.5
    d = np.sqrt(((fa - fb) ** 2).reshape(64, -1).sum(1))
    assert (d[~close] < margin).any() and (d[~close] > margin).any()
    expected = np.where(close, d, np.maximum(0.0, margin - d)).mean()
    got = contrastive_loss(torch.tensor(fa), torch.tensor(fb), torch.tensor(close), margin)
    # D's error: fa, fb and fa - fb round (<= 2u(|fa| + |fb|) each), 32 squares summed (gamma(33), halved
    # by the sqrt), the sqrt (u); then m - D rounds (u m) and the mean of 64 (gamma(65)). ~100u here.
    err_d = 2 * U * np.sqrt(((np.abs(fa) + np.abs(fb)) ** 2).reshape(64, -1).sum(1)) + (gamma(33) / 2 + U) * d
    bound = (err_d + U * np.where(close, 0.0, margin)).mean() + gamma(65) * expected
    np.testing.assert_allclose(float(got), expected, rtol=0, atol=bound)


def test_contrastive_gradient_pulls_close_and_pushes_far():
    fa = torch.zeros(2, 3, requires_grad=True)
    fb = torch.tensor([[3.0, 4.0, 0.0], [0.6, 0.8, 0.0]])  # D = 5 and D = 1
    loss = contrastive_loss(fa, fb, torch.tensor([True, False]), margin=10.0)
    loss.backward()
    # dL/dfa for a close pair is -(fb - fa) / D / n: towards fb; for a far pair inside the margin, away from fb.
    # float32: fb = 0.6, 0.8 round (u), D = sqrt(0.36 + 0.64) errs <= 3u, sqrt's backward divides (u)
    # and multiplies by the difference (u): <= 6u, 8u with a margin (3, 4, 5 are exact: <= 2u).
    np.testing.assert_allclose(fa.grad[0].numpy(), -np.array([3.0, 4.0, 0.0]) / 5 / 2, rtol=8 * U)
    np.testing.assert_allclose(fa.grad[1].numpy(), np.array([0.6, 0.8, 0.0]) / 1 / 2, rtol=8 * U)
    # sqrt(0 + 1e-12) in float32: 1e-12 rounds (u, halved by the sqrt), the sqrt rounds (u)
    assert float(feature_distance(torch.ones(1, 4), torch.ones(1, 4))) == pytest.approx(1e-6, rel=2 * U)


def test_egomotion_loss_is_sum_of_cross_entropies():
    rng = np.random.default_rng(1)
    logits = {k: rng.normal(size=(16, n)) for k, n in (("tx", 7), ("ty", 7), ("rotation", 20))}
    labels = {k: rng.integers(0, v.shape[1], 16) for k, v in logits.items()}
    expected = sum(-log_softmax(v, axis=1)[np.arange(16), labels[k]].mean() for k, v in logits.items())
    got = egomotion_loss({k: torch.tensor(v) for k, v in logits.items()}, {k: torch.tensor(v) for k, v in labels.items()})
    # float32 cross-entropy of |logits| <= 3.2, n <= 20 classes: per sample <= 55u absolute (logits and
    # x - max round, 6.4u each, times the loss's Lipschitz 2; exp at 2 ulp and the 20-term sum, 23u
    # relative inside the log; log and the subtraction, 12u); the mean of 16 terms ~2.7 each (16u x 2.7)
    # and the sum of 3 heads (2u x 8.2): <= 310u of 8.2, 38u relative (exp/log per ATen's 1-2 ulp kernels).
    assert max(np.abs(v).max() for v in logits.values()) <= 3.2
    np.testing.assert_allclose(float(got), expected, rtol=38 * U)
    with pytest.raises(KeyError):
        egomotion_loss({"tx": torch.zeros(2, 7)}, {})

