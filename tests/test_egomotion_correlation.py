"""The correlation top of the natural-image egomotion network (the scaled variant)."""
import torch

from features.caffenet import CaffeNet
from features.egomotion.correlation import correlation, correlation_siamese
from features.egomotion.networks import NATURAL_HEADS, natural_siamese, natural_trunk


def test_correlation_is_one_at_the_true_displacement_and_lower_elsewhere():
    g = torch.Generator().manual_seed(0)
    big = torch.randn(2, 16, 12, 12, generator=g)
    fa = big[:, :, 2:9, 2:9]  # 7 x 7 window
    for dy, dx in [(0, 0), (1, -2), (-2, 1)]:
        fb_full = big[:, :, 2 + dy : 9 + dy, 2 + dx : 9 + dx]  # fb(p) = fa(p + (dy, dx)) -> fa(p) = fb(p - d)
        c = correlation(fa, fb_full, 2)
        assert c.shape == (2, 25, 7, 7)
        k = (-dy + 2) * 5 + (-dx + 2)  # fa at p matches fb at p - d
        inner = c[:, :, 2:5, 2:5]  # every displacement's partner inside the map
        torch.testing.assert_close(inner[:, k], torch.ones_like(inner[:, k]), rtol=0, atol=1e-5)
        others = torch.cat([inner[:, :k], inner[:, k + 1 :]], 1)
        assert float(others.abs().max()) < 0.95  # random 16-d vectors: no other displacement matches
    # outside the map the partner is missing: 0
    c = correlation(fa, fa, 2)
    assert float(c[:, 0, 0, 0].abs().max()) == 0.0


def test_correlation_net_heads_and_its_base_loads_into_caffenet():
    torch.manual_seed(0)
    net = natural_siamese(99, top="correlation").eval()
    a, b = torch.rand(2, 3, 99, 99), torch.rand(2, 3, 99, 99)
    out = net(a, b)
    assert {k: tuple(v.shape) for k, v in out.items()} == {k: (2, n) for k, n in NATURAL_HEADS.items()}
    CaffeNet().features.load_state_dict(net.base.state_dict(), strict=True)
    # the top sees the base's relu5 maps: the same as running the base alone
    fa, fb = net.pair_features(a, b)
    torch.testing.assert_close(fa, net.base(a), rtol=1e-4, atol=1e-4)
    # a bad level is one clear error
    try:
        correlation_siamese(natural_trunk()[:-1], 99, {"relu9": 1})
    except ValueError as exc:
        assert "relu9" in str(exc)
    else:
        raise AssertionError("no error for a missing layer")
