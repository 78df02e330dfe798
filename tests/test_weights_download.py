"""features.weights: ``--weights imagenet`` downloads torchvision's file into the torch hub cache on first use.

The file is served by a loopback HTTP server (nothing leaves the machine): the conv trunk of a seeded random
AlexNet, saved with ``torch.save`` and named as torchvision names its files, with the first hex digits of its
own SHA256 (``alexnet-trunk-<8 hex>.pth``). The server counts the requests it answers.
"""
from __future__ import annotations

import hashlib
import http.server
import io
import threading
from contextlib import contextmanager

import pytest
import torch
import torchvision

from encoding.base.errors import InputError
from features.weights import build_architecture, imagenet_file, load_weights

NODES = ["features.4"]  # conv2: the trunk file covers it, so only the trunk is served (10 MB, not 233 MB)


@pytest.fixture(scope="module")
def trunk() -> tuple[dict[str, torch.Tensor], bytes, str]:
    """The served state_dict, its bytes and their SHA256."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(11)
        net = torchvision.models.alexnet(weights=None)
    state = {k: v.clone() for k, v in net.state_dict().items() if k.startswith("features.")}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    data = buffer.getvalue()
    return state, data, hashlib.sha256(data).hexdigest()


@pytest.fixture
def hub(tmp_path, monkeypatch):
    """The torch hub's checkpoints directory, under tmp_path (TORCH_HOME), not yet created."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    checkpoints = tmp_path / "torch" / "hub" / "checkpoints"
    # torch.hub.set_dir() elsewhere in the session would win over TORCH_HOME: make sure it did not
    assert imagenet_file("alexnet").path.parent == checkpoints
    return checkpoints


@contextmanager
def serving(files: dict[str, bytes]):
    """A loopback HTTP server for ``files`` (name -> bytes) in a thread; yields (base URL, request count)."""
    requests: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # http.server's name for it
            requests.append(self.path)
            data = files.get(self.path.lstrip("/"))
            if data is None:
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args):  # keep the test's output quiet
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", requests
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
        assert not thread.is_alive()


def load_imagenet(url: str):
    with torch.device("meta"):
        skeleton = build_architecture("alexnet")[0]
    return load_weights("alexnet", "imagenet", 0, skeleton, NODES, imagenet_url=url)


def test_default_url_and_cache_path_are_torchvisions(hub):
    found = imagenet_file("alexnet")
    assert found.url == torchvision.models.AlexNet_Weights.IMAGENET1K_V1.url
    assert found.path == hub / "alexnet-owt-7be5be79.pth" and found.hash_prefix == "7be5be79"
    assert not hub.exists()  # naming the file reads and downloads nothing


def test_first_use_downloads_into_the_cache(hub, trunk, capsys):
    """The served file lands in the cache and its tensors are the network's; a progress bar is shown."""
    state, data, digest = trunk
    name = f"alexnet-trunk-{digest[:8]}.pth"
    with serving({name: data}) as (base, requests):
        net, info = load_imagenet(f"{base}/{name}")
    assert requests == [f"/{name}"]
    assert sorted(p.name for p in hub.iterdir()) == [name]  # no .partial left beside it
    assert (hub / name).read_bytes() == data
    loaded = net.state_dict()
    for key, tensor in state.items():
        assert torch.equal(loaded[key], tensor), key
    assert info["kind"] == "imagenet" and info["name"] == "AlexNet_Weights.IMAGENET1K_V1"
    assert info["file_sha256"] == digest
    assert "100%" in capsys.readouterr().err  # torch.hub's progress bar


def test_second_use_reads_the_cache(hub, trunk):
    _, data, digest = trunk
    name = f"alexnet-trunk-{digest[:8]}.pth"
    with serving({name: data}) as (base, requests):
        _, first = load_imagenet(f"{base}/{name}")
        _, second = load_imagenet(f"{base}/{name}")
    assert len(requests) == 1
    assert second == first


def test_a_file_that_does_not_match_its_hash_is_refused(hub, trunk):
    _, data, digest = trunk
    wrong = ("0" if digest[0] != "0" else "1") + digest[1:8]
    name = f"alexnet-trunk-{wrong}.pth"
    refused = pytest.raises(InputError, match=f"do not match the SHA256 prefix.*expected \"{wrong}\"")
    with serving({name: data}) as (base, requests), refused as err:
        load_imagenet(f"{base}/{name}")
    assert len(requests) == 1
    assert "\n" not in str(err.value) and str(hub / name) in str(err.value)
    assert not hub.parent.parent.exists()  # neither the file nor its .partial, nor the directories made for it


def test_without_network_the_error_is_one_line(hub, trunk):
    _, data, digest = trunk
    name = f"alexnet-trunk-{digest[:8]}.pth"
    with serving({name: data}) as (base, requests):
        pass  # the server is stopped: its port now refuses connections
    url = f"{base}/{name}"
    with pytest.raises(InputError) as err:
        load_imagenet(url)
    message = str(err.value)
    assert "\n" not in message
    assert url in message and str(hub / name) in message and "Connection refused" in message
    assert "copy it to" in message and "no network" not in message
    assert requests == [] and not hub.parent.parent.exists()
