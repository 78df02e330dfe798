"""features.convnet: layers equal a plain forward pass; weights; fast path.

References are hook-free reimplementations: the same torchvision/CaffeNet model
built independently (same seed), the preprocessing written out here, and the
layers read by slicing ``model.features`` / ``model.classifier``.
"""
from __future__ import annotations

import hashlib
import urllib.error

import numpy as np

import pytest
import torch
import torch.nn.functional as F
import torchvision

from encoding.base.errors import InputError
from encoding.base.hardware import fast_path
from features.caffenet import CAFFENET_LAYERS, CaffeNet
from features.convnet import FAST_PATH_MIN_R, fast_path_agreement, load_convnet
from features.weights import ALEXNET_LAYERS, state_dict_sha256

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def plain_input(images: np.ndarray, size: int) -> torch.Tensor:
    """The preprocessing contract, written out: whole-image antialiased bilinear resize, [0,1], ImageNet norm.

    Contiguous NCHW, as the contract's input (the resize of a permuted uint8 image is channels_last): the
    networks then run the same kernels on both sides, and float32 layers compare exactly.
    """
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return ((x.float() / 255 - MEAN) / STD).contiguous()


def plain_alexnet(model, x):
    f, c = model.features, model.classifier
    with torch.no_grad():
        pooled = torch.flatten(model.avgpool(f(x)), 1)
        out = {"conv1": f[:2](x), "conv2": f[:5](x), "conv3": f[:8](x), "conv4": f[:10](x), "conv5": f[:12](x)}
        out.update(fc6=c[:3](pooled), fc7=c[:6](pooled))
    return out


def plain_caffenet(model, x):
    f, c = model.features, model.classifier
    with torch.no_grad():
        pooled = torch.flatten(f(x), 1)
        out = {"conv1": f[:2](x), "conv2": f[:6](x), "conv3": f[:10](x), "conv4": f[:12](x), "conv5": f[:14](x)}
        out.update(fc6=c[:2](pooled), fc7=c[:5](pooled))
    return out


def seeded(build, seed):
    torch.manual_seed(seed)
    return build().eval()


# The extractor runs the very modules of the reference on the same float32 tensor (same layout, same
# batch): the same kernels sum in the same order, bit for bit on any CPU. (With a channels_last
# reference, oneDNN's NHWC kernels sum otherwise: 3e-6 of the largest value here, and no useful
# worst-case bound through seven layers.)
def assert_layers_equal(got: dict, ref: dict, rel: float = 0.0):
    assert list(got) == list(ref)
    for k in ref:
        r = ref[k].reshape(len(ref[k]), -1)
        assert got[k].shape == r.shape and got[k].dtype == torch.float32, k
        err = (got[k] - r).abs().max().item() / r.abs().max().item()
        assert err <= rel, f"{k}: relative error {err}"


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def plain_alexnet_model():
    return seeded(torchvision.models.alexnet, 0)


@pytest.fixture(scope="module")
def plain_caffenet_model():
    return seeded(CaffeNet, 0)


@pytest.fixture(scope="module")
def alexnet():
    return load_convnet("alexnet", weights="random", seed=0)


@pytest.fixture(scope="module")
def caffenet():
    return load_convnet("caffenet", weights="random", seed=0)


def test_alexnet_layers_equal_plain_forward(alexnet, plain_alexnet_model, images):
    assert alexnet.layers == list(ALEXNET_LAYERS) and alexnet.nodes == ALEXNET_LAYERS
    assert alexnet.nodes["conv1"] == "features.1" and alexnet.nodes["fc7"] == "classifier.5"
    ref = plain_alexnet(plain_alexnet_model, plain_input(images, 224))
    got = alexnet(images)
    assert_layers_equal(got, ref)
    assert {k: alexnet.layer_shapes[k] for k in ref} == {k: tuple(v.shape[1:]) for k, v in ref.items()}
    assert all(got[k].min() >= 0 for k in got)  # ReLU outputs, not the convolutions before them


def test_caffenet_layers_equal_plain_forward(caffenet, plain_caffenet_model, images):
    assert caffenet.nodes == CAFFENET_LAYERS and caffenet.input_size == 227
    ref = plain_caffenet(plain_caffenet_model, plain_input(images, 227))
    assert_layers_equal(caffenet(images), ref)
    assert caffenet.layer_shapes["conv1"] == (96, 55, 55) == tuple(ref["conv1"].shape[1:])


def test_node_before_inplace_relu_is_not_overwritten(tmp_path, plain_alexnet_model, images):
    trunk = tmp_path / "trunk.pt"
    torch.save({k: v for k, v in plain_alexnet_model.state_dict().items() if k.startswith("features.")}, trunk)
    net = load_convnet("alexnet", weights=trunk, layers=["pre1=features.0", "conv1"])
    with torch.no_grad():
        pre = plain_alexnet_model.features[0](plain_input(images, 224))
    got = net(images)
    assert_layers_equal({"pre1": got["pre1"]}, {"pre1": pre})
    assert got["pre1"].min() < 0 and torch.equal(got["conv1"], got["pre1"].clamp_min(0))


def test_preprocessing_resizes_whole_image(alexnet):
    image = np.zeros((1, 64, 128, 3), np.uint8)
    image[:, :, 96:] = 255  # the right quarter is white: a centre crop would drop it
    x = alexnet.preprocessing(image)
    white, black = (1 - MEAN) / STD, (0 - MEAN) / STD
    assert x.shape == (1, 3, 224, 224)
    # uniform columns resize to exactly 255 and 0 (the fixed-point weights sum to one), then take the same
    # float32 steps as white and black: exact
    torch.testing.assert_close(x[0, :, :, -1], white[0, :, 0].expand(3, 224), rtol=0, atol=0)
    torch.testing.assert_close(x[0, :, :, 0], black[0, :, 0].expand(3, 224), rtol=0, atol=0)
    # the white quarter stays a quarter of the width: upsampling 128 -> 224 blends input columns 95 and 96
    # only into output columns 167 and 168, the two that may land on either side of the mean
    assert abs(int((x[0, 0, 0] > 0).sum()) - 56) <= 2


def test_padding_keeps_the_aspect_ratio():
    """``pad``: a 64 x 128 image sits centred in a 128 x 128 square of the ImageNet mean (0 after normalising)."""
    from features.convnet import Preprocessing

    image = np.full((1, 64, 128, 3), 255, np.uint8)
    square = Preprocessing(128, aspect="pad")(image)  # input 128: the square needs no resize
    assert square.shape == (1, 3, 128, 128)
    white = ((1 - MEAN) / STD)[0, :, 0, 0]
    mean_colour = (torch.tensor([round(255 * m) for m in MEAN.flatten().tolist()]) / 255 - MEAN.flatten()) / STD.flatten()
    torch.testing.assert_close(square[0, :, 32:96].amin((1, 2)), white, rtol=0, atol=0)  # the image, whole
    torch.testing.assert_close(square[0, :, 32:96].amax((1, 2)), white, rtol=0, atol=0)
    for band in (square[0, :, :32], square[0, :, 96:]):  # the padding: within rounding of the mean, |x| < 0.5/255/std
        assert torch.equal(band.amin((1, 2)), band.amax((1, 2)))
        torch.testing.assert_close(band[:, 0, 0], mean_colour.float(), rtol=0, atol=1e-6)
        assert float(band.abs().max()) < 0.5 / 255 / float(STD.min())
    stretched = Preprocessing(128)(image)
    assert bool((stretched == white.view(3, 1, 1)).all())  # stretching fills the square with the image
    # a square image is the same either way
    sq = np.random.default_rng(0).integers(0, 256, (2, 50, 50, 3), dtype=np.uint8)
    assert torch.equal(Preprocessing(96, aspect="pad")(sq), Preprocessing(96)(sq))
    with pytest.raises(InputError, match="--resize must be one of stretch, pad"):
        Preprocessing(96, aspect="crop")


@pytest.mark.parametrize("name", ["alexnet", "caffenet"])
def test_fast_path_agrees_with_fp32(name, alexnet, caffenet, images):
    net = alexnet if name == "alexnet" else caffenet
    r = fast_path_agreement(net, images, batch_size=3)
    assert list(r) == net.layers
    assert min(r.values()) >= FAST_PATH_MIN_R, r  # the documented criterion for taking the fast path
    fast, exact = net(images[:3], fast=True), net(images[:3])
    assert all(fast[k].dtype == torch.float32 and fast[k].shape == exact[k].shape for k in exact)
    # the pooled r of one layer, computed independently on the first batch
    r_fc7 = np.corrcoef(fast["fc7"].ravel(), exact["fc7"].ravel())[0, 1]
    # Both compare the same outputs, r_fc7 on the first 3 images, r["fc7"] on all 6: two correlations <= 1
    # differ by at most how far the lower is below 1, plus r["fc7"]'s float32 dot products over n = 3 x 4096
    # terms (sqrt(n) u in practice, times E[x^2] / var x <= pi / (pi - 1) for ReLU outputs), each side
    rounding = 2 * np.sqrt(3 * 4096) * 2.0**-24 * np.pi / (np.pi - 1)
    assert abs(r_fc7 - r["fc7"]) <= 1 - min(r_fc7, r["fc7"]) + rounding and r_fc7 >= FAST_PATH_MIN_R
    assert net.fast_plan == fast_path("cpu")  # the one rule of encoding.base.hardware, asked once
    if net.fast_plan.reduced:
        assert not torch.equal(fast["conv5"], exact["conv5"])  # a lower-precision path really ran


def test_state_dict_file_round_trip(tmp_path, images, caffenet, plain_caffenet_model):
    path = tmp_path / "caffenet.pt"
    torch.save(plain_caffenet_model.state_dict(), path)  # a random CaffeNet, seed 0
    from_file = load_convnet("caffenet", weights=path)
    assert_layers_equal(from_file(images), caffenet(images), rel=0)
    info = from_file.weights_info
    assert info["kind"] == "file" and info["file_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert info["state_dict_sha256"] == caffenet.weights_info["state_dict_sha256"]
    assert "partial" not in info


def test_conv_trunk_state_dict_serves_conv_layers_only(tmp_path, images, caffenet, plain_caffenet_model):
    trunk = tmp_path / "trunk.pt"  # as the egomotion study's base network is saved
    features = {k: v for k, v in plain_caffenet_model.state_dict().items() if k.startswith("features.")}
    torch.save({k[len("features."):]: v for k, v in features.items()}, trunk)
    net = load_convnet("caffenet", weights=trunk, layers=["conv1", "conv5"])
    ref = caffenet(images)
    assert_layers_equal(net(images), {k: ref[k] for k in ("conv1", "conv5")}, rel=0)
    assert "partial" in net.weights_info
    with pytest.raises(InputError, match="trunk.pt: does not fit caffenet"):
        load_convnet("caffenet", weights=trunk, layers=["conv5", "fc6"])
    # a training script's wrappers ({"state_dict": ...}, "module.", a siamese net's "base." with its
    # own "top." head) load the same trunk
    wrapped = tmp_path / "siamese.pt"
    siamese = {f"module.base.{k[len('features.'):]}": v for k, v in features.items()}
    siamese["module.top.fc.weight"] = torch.zeros(2, 512)
    torch.save({"epoch": 3, "state_dict": siamese}, wrapped)
    again = load_convnet("caffenet", weights=wrapped, layers=["conv5"])
    assert torch.equal(again(images)["conv5"], ref["conv5"])
    assert again.weights_info["renamed"] == {"dropped_prefix": "module.base.", "added_prefix": "features."}


def test_weights_that_do_not_fit_are_refused(tmp_path, plain_alexnet_model, plain_caffenet_model):
    alex = tmp_path / "alexnet.pt"
    torch.save({k: v for k, v in plain_alexnet_model.state_dict().items() if k.startswith("features.")}, alex)
    with pytest.raises(InputError, match=r"alexnet\.pt: does not fit caffenet"):
        load_convnet("caffenet", weights=alex, layers=["conv1"])
    state = {k: v for k, v in plain_caffenet_model.state_dict().items() if k.startswith("features.")}
    state["features.conv1.weight"] = torch.zeros(64, 3, 11, 11)
    torch.save(state, tmp_path / "shape.pt")
    with pytest.raises(InputError, match="shape.pt: does not fit caffenet.*wrong shape"):
        load_convnet("caffenet", weights=tmp_path / "shape.pt", layers=["conv1"])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pt: cannot be read"):
        load_convnet("alexnet", weights=tmp_path / "junk.pt")
    with pytest.raises(InputError, match="does not exist"):
        load_convnet("alexnet", weights=tmp_path / "missing.pt")


def test_imagenet_weights_come_from_the_hub_cache(tmp_path, monkeypatch, images, plain_alexnet_model):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def offline(url, dst, *args, **kwargs):  # no download on any machine: the first use finds no network
        raise urllib.error.URLError("offline for this test")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    with pytest.raises(InputError, match="not in the torch hub cache.*state_dict") as err:
        load_convnet("alexnet", weights="imagenet")
    cached = tmp_path / "hub" / "checkpoints" / torchvision.models.AlexNet_Weights.IMAGENET1K_V1.url.rsplit("/", 1)[1]
    assert str(cached) in str(err.value)
    cached.parent.mkdir(parents=True)
    # the cache holds a stand-in (the conv trunk of the seed-0 net: small and known)
    torch.save({k: v for k, v in plain_alexnet_model.state_dict().items() if k.startswith("features.")}, cached)
    net = load_convnet("alexnet", weights="imagenet", layers=["conv2"], seed=4)
    assert net.weights_info["kind"] == "imagenet" and net.weights_info["name"] == "AlexNet_Weights.IMAGENET1K_V1"
    ref = plain_alexnet(plain_alexnet_model, plain_input(images, 224))
    assert_layers_equal(net(images), {"conv2": ref["conv2"]})
    with pytest.raises(InputError, match="caffenet has no torchvision ImageNet weights"):
        load_convnet("caffenet", weights="imagenet")


def test_random_weights_are_seeded(alexnet, plain_alexnet_model):
    state = torch.random.get_rng_state()
    other = load_convnet("alexnet", seed=1, layers=["conv1"])
    assert torch.equal(state, torch.random.get_rng_state())  # the caller's random stream is untouched
    assert other.weights_info["state_dict_sha256"] != alexnet.weights_info["state_dict_sha256"]
    assert alexnet.weights_info["state_dict_sha256"] == state_dict_sha256(plain_alexnet_model.state_dict())


def test_other_torchvision_model_by_node_names(images):
    net = load_convnet("resnet18", seed=0, layers=["layer1.0.add", "layer1", "pool=avgpool"])
    m = net._net  # its modules, called by hand
    x = plain_input(images[:2], 224)
    with torch.no_grad():
        h = m.maxpool(m.relu(m.bn1(m.conv1(x))))
        b = m.layer1[0]
        add = b.bn2(b.conv2(b.relu(b.bn1(b.conv1(h))))) + h  # read before the block's in-place ReLU
        l1 = m.layer1(h)
        pool = torch.flatten(m.avgpool(m.layer4(m.layer3(m.layer2(l1)))), 1)
    assert_layers_equal(net(images[:2]), {"layer1.0.add": add, "layer1": l1, "pool": pool})
    assert net.layer_shapes["pool"] == (512, 1, 1)
    with pytest.raises(InputError, match="--layers"):
        load_convnet("resnet18")
    with pytest.raises(InputError, match="no layer or graph node 'layer9'"):
        load_convnet("resnet18", layers=["layer9"])
    with pytest.raises(InputError, match="unknown model 'alexnett'.*alexnet"):
        load_convnet("alexnett")
