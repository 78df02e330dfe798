"""The seed's network notation builds the layers it names."""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from encoding.base.errors import InputError
from features.caffenet import CaffeNet
from features.egomotion.networks import digit_siamese, finetune_classifier, natural_siamese
from features.egomotion.notation import LayerDefaults, OutputHeads, build_network, output_shape, parse_notation

U = 2.0 ** -24  # float32 unit roundoff


def float32_error_bound(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Elementwise bound on |float32 net(x) - exact net(x)| for any summation order (Higham, Thm 3.5).

    A K-term dot product plus bias errs by <= gamma(K + 1) (|W| |x| + |b|), gamma(n) = n u / (1 - n u);
    errors already in x pass through |W|; ReLU and max-pooling are exact and 1-Lipschitz.
    """
    x, e = x.double(), torch.zeros_like(x, dtype=torch.float64)
    with torch.no_grad():
        for m in net:
            if isinstance(m, nn.Conv2d):
                def conv(t, w, b=None):
                    return F.conv2d(t, w, b, m.stride, m.padding, m.dilation, m.groups)
                w, b, k = m.weight.double(), m.bias.double(), m.weight[0].numel() + 1
                e = conv(e, w.abs()) + k * U / (1 - k * U) * conv(x.abs() + e, w.abs(), b.abs())
                x = conv(x, w, b)
            else:
                assert isinstance(m, (nn.ReLU, nn.MaxPool2d)), m
                x, e = m(x), m(e)
    return e


def test_parse_tokens():
    layers = parse_notation("C96-P-C256-P")
    assert [(l.kind, l.units) for l in layers] == [("conv", 96), ("pool", 0), ("conv", 256), ("pool", 0)]
    assert layers[0].kernel == 5 and layers[1].kernel == 2 and layers[1].stride == 2
    c, p, d = parse_notation("C96k11s4p2-P3s2-D0.3")
    assert (c.kernel, c.stride, c.padding) == (11, 4, 2)
    assert (p.kernel, p.stride) == (3, 2)
    assert d.p == pytest.approx(0.3, rel=0, abs=0)  # float("0.3"): the same double
    assert parse_notation("F1000-D-Op")[1].p == 0.5


@pytest.mark.parametrize("bad", ["", "C96--P", "X5", "Op-F10", "C", "F1000-Dx"])
def test_bad_notation_is_refused(bad):
    with pytest.raises(InputError):
        parse_notation(bad)


def test_digit_bcnn_layers_and_plain_forward():
    net = build_network("C96-P-C256-P", (1, 28, 28))
    convs = [m for m in net if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [(1, 96, (5, 5)), (96, 256, (5, 5))]
    assert sum(isinstance(m, nn.MaxPool2d) for m in net) == 2
    assert sum(isinstance(m, nn.ReLU) for m in net) == 2
    # 28 -conv5-> 24 -pool2-> 12 -conv5-> 8 -pool2-> 4
    assert output_shape(net, (1, 28, 28)) == (256, 4, 4)
    x = torch.randn(3, 1, 28, 28)
    ref = F.max_pool2d(F.relu(F.conv2d(x, net.conv1.weight, net.conv1.bias)), 2)
    ref = F.max_pool2d(F.relu(F.conv2d(ref, net.conv2.weight, net.conv2.bias)), 2)
    # the modules make these very calls on the same tensors: the same kernels, bit for bit
    torch.testing.assert_close(net(x), ref, rtol=0, atol=0)


def test_top_network_with_heads():
    net = build_network("F1000-D-Op", (512, 4, 4), heads={"tx": 7, "ty": 7, "rotation": 20}).eval()
    assert isinstance(net.flatten, nn.Flatten)
    assert (net.fc1.in_features, net.fc1.out_features) == (8192, 1000)
    assert isinstance(net.drop1, nn.Dropout) and net.drop1.p == 0.5
    assert isinstance(net.output, OutputHeads)
    x = torch.randn(2, 512, 4, 4)
    out = net(x)
    assert {k: v.shape[1] for k, v in out.items()} == {"tx": 7, "ty": 7, "rotation": 20}
    hidden = F.relu(F.linear(x.flatten(1), net.fc1.weight, net.fc1.bias))
    # the same F.linear calls on the same tensors (dropout is the identity in eval): bit for bit
    torch.testing.assert_close(out["rotation"], F.linear(hidden, net.output.heads["rotation"].weight, net.output.heads["rotation"].bias),
                               rtol=0, atol=0)
    with pytest.raises(InputError):
        build_network("F10-Op", (4,))  # Op without heads


def test_natural_top_and_shrinking_input():
    top = build_network("C256-C128-F500-D-Op", (512, 3, 3), heads={"zoom": 20}, defaults=LayerDefaults(conv_kernel=3, conv_padding=1))
    assert top.conv1.kernel_size == (3, 3) and top.conv1.padding == (1, 1)
    assert (top.conv2.in_channels, top.conv2.out_channels) == (256, 128)
    assert top.fc1.in_features == 128 * 3 * 3
    with pytest.raises(InputError):
        build_network("C96-P-C256-P", (1, 8, 8))


def test_siamese_shares_weights_and_trunk_loads_into_caffenet():
    net = digit_siamese().eval()
    a, b = torch.randn(2, 1, 28, 28), torch.randn(2, 1, 28, 28)
    fa, fb = net.pair_features(a, b)
    # pair_features runs a batch of 4, base(a) one of 2: a kernel may sum in another order for another batch
    # size, so each may err by the worst-case float32 bound (~1e-3 of the largest value here).
    torch.testing.assert_close(fa, net.base(a), rtol=0, atol=2 * float(float32_error_bound(net.base, a).max()))
    torch.testing.assert_close(fb, net.base(b), rtol=0, atol=2 * float(float32_error_bound(net.base, b).max()))
    assert net.top.fc1.in_features == 2 * 256 * 4 * 4
    nat = natural_siamese(67)
    CaffeNet().features.load_state_dict(nat.base.state_dict(), strict=True)
    clf = finetune_classifier(net.base, (1, 28, 28), 10)
    assert clf(a).shape == (2, 10) and clf.top.fc1.out_features == 500
