"""Architectures and their weights: built with their own init (seeded), from ImageNet or from a state_dict file.

Weights (contract): ``"random"`` (``torch.manual_seed(seed)`` before
construction, the model's own init), ``"imagenet"`` (torchvision's file in the
torch hub cache, downloaded there on first use as torchvision does, its SHA256
checked against the prefix in its name: :func:`fetch_imagenet_file`) or the path of a
state_dict file, whose keys are renamed to fit (a ``module.`` or siamese
``base.`` prefix dropped, ``features.`` added for a bare conv trunk). Every
network is identified by the sha256 of its tensors (and of its file).

A weights file may have a sidecar (:func:`read_sidecar`): ``X.json`` beside
``X.pt`` naming it in its ``"weights"`` key, as egomotion pretraining writes
``caffenet.json`` beside ``caffenet.pt`` to say which layers it trained. Its
content is recorded with the weights (``weights_info["sidecar"]``) and
:func:`sidecar_note` says it in one line; it never changes what is loaded.
"""
from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import os
import urllib.error
from collections import OrderedDict
from dataclasses import dataclass
from difflib import get_close_matches
from pathlib import Path
from typing import Mapping
from urllib.parse import urlparse

import torch
from torch import nn

from encoding.base.errors import InputError
from features.caffenet import CAFFENET_LAYERS, CaffeNet
from features.caffenet import INPUT_SIZE as CAFFENET_INPUT_SIZE

#: Layer name -> graph node of torchvision's AlexNet (the ReLU outputs).
ALEXNET_LAYERS = OrderedDict(
    conv1="features.1",
    conv2="features.4",
    conv3="features.7",
    conv4="features.9",
    conv5="features.11",
    fc6="classifier.2",
    fc7="classifier.5",
)


def state_dict_sha256(state: Mapping[str, torch.Tensor], keys: list[str] | None = None) -> str:
    """sha256 over names, dtypes, shapes and bytes of the tensors (sorted by name)."""
    digest = hashlib.sha256()
    for name in sorted(keys if keys is not None else state):
        t = state[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself: no copy
    return digest.hexdigest()


def file_sha256(path: str | Path, block: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(block), b""):
            digest.update(chunk)
    return digest.hexdigest()


def build_architecture(model: str) -> tuple[nn.Module, int, "OrderedDict[str, str] | None"]:
    """Architecture with its own init, its input size and its named layers (if it has some)."""
    import torchvision

    if model == "caffenet":
        return CaffeNet(), CAFFENET_INPUT_SIZE, CAFFENET_LAYERS
    if model == "alexnet":
        return torchvision.models.alexnet(weights=None), 224, ALEXNET_LAYERS
    available = torchvision.models.list_models(module=torchvision.models)
    if model not in available:
        close = get_close_matches(model, available + ["alexnet", "caffenet"], n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise InputError(f"unknown model {model!r}{hint}; use alexnet, caffenet or a torchvision classification model")
    net = torchvision.models.get_model(model, weights=None)
    try:
        size = int(torchvision.models.get_model_weights(model).DEFAULT.transforms().crop_size[0])
    except Exception:  # a model without published weights: the common ImageNet size
        size = 224
    return net, size, None


@dataclass(frozen=True)
class ImageNetFile:
    """Where torchvision's ImageNet weights of a model live: the torch hub cache, and where to download them."""

    name: str  # the weights enum, e.g. AlexNet_Weights.IMAGENET1K_V1
    path: Path  # the file in the torch hub cache
    url: str

    @property
    def cached(self) -> bool:
        return self.path.is_file()

    @property
    def hash_prefix(self) -> str | None:
        """The first hex digits of the file's SHA256, read from its name as torch.hub does (``...-7be5be79.pth``)."""
        match = torch.hub.HASH_REGEX.search(self.path.name)
        return match.group(1) if match else None


def imagenet_file(model: str, url: str | None = None) -> ImageNetFile:
    """The ImageNet weights file of ``model`` (nothing is read or downloaded); InputError for caffenet.

    Parameters
    ----------
    model : str
        A torchvision classification model name (``"alexnet"`` ...).
    url : str, optional
        Where to download it from instead of torchvision's URL (a mirror; tests use a loopback
        server). The file in the cache is named after the URL's last component, and that name
        carries the hash prefix the download is checked against.
    """
    import torchvision

    if model == "caffenet":
        raise InputError(
            "caffenet has no torchvision ImageNet weights; pass --weights PATH to a CaffeNet state_dict "
            "(e.g. converted from Caffe's bvlc_reference_caffenet)"
        )
    entry = torchvision.models.get_model_weights(model).DEFAULT
    url = url or entry.url
    filename = os.path.basename(urlparse(url).path)
    return ImageNetFile(str(entry), Path(torch.hub.get_dir()) / "checkpoints" / filename, url)


def fetch_imagenet_file(found: ImageNetFile, progress: bool = True) -> Path:
    """``found.path``, downloaded from ``found.url`` first when it is not in the cache.

    As torchvision's first use: :func:`torch.hub.download_url_to_file` with a progress bar on
    stderr, the SHA256 checked against the prefix in the file name. It writes a temporary
    ``.partial`` file beside the target and renames it only once the hash matched (removing it
    otherwise, or on an interrupt), so the cache never holds a partial or damaged file; the
    directories made for it are removed again when the download fails. A file already in the
    cache is used as it is (torch does not check it again either).

    Raises
    ------
    InputError
        The download failed (no network, refused, timed out, HTTP error, cache not writable),
        naming the URL, the cache path and how to put the file there by hand; or the downloaded
        file's hash does not match its name.
    """
    if found.cached:
        return found.path
    by_hand = (
        f"download {found.url} on a machine that can reach it and copy it to {found.path} (or set TORCH_HOME "
        f"to a directory whose hub/checkpoints/ holds it), or pass --weights PATH to a state_dict file"
    )
    # A failed download leaves no new directory either (e.g. ~/.cache/torch offline): those it made, deepest first.
    made = [d for d in (found.path.parent, *found.path.parent.parents) if not d.exists()]
    try:
        found.path.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(found.url, str(found.path), hash_prefix=found.hash_prefix, progress=progress)
    except (OSError, http.client.HTTPException) as exc:  # URLError, refused, timeouts, a connection cut short
        # urlopen wraps the socket's error: "[Errno 111] Connection refused" says more than "<urlopen error ...>"
        wrapped = isinstance(exc, urllib.error.URLError) and not isinstance(exc, urllib.error.HTTPError)
        cause = exc.reason if wrapped else exc
        raise InputError(
            f"ImageNet weights {found.name} are not in the torch hub cache and could not be downloaded "
            f"({_one_line(cause) or type(cause).__name__}): {by_hand}"
        ) from None
    except RuntimeError as exc:
        if not str(exc).startswith("invalid hash value"):  # torch.hub's wording for a hash mismatch
            raise
        raise InputError(
            f"ImageNet weights {found.name} downloaded from {found.url} do not match the SHA256 prefix in their name "
            f"({_one_line(exc)}), so nothing was put at {found.path}: try again, or {by_hand}"
        ) from None
    finally:
        if not found.cached:
            for directory in made:
                with contextlib.suppress(OSError):  # not empty: something else was put there meanwhile
                    directory.rmdir()
    return found.path


def _one_line(exc: object) -> str:
    """An exception's text as a phrase for a one-line message: its first line, 200 characters at most ("" if none)."""
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else ""


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise InputError("weights file does not exist (use random, imagenet or a state_dict file)", path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        reason = f"{type(exc).__name__}: {_one_line(exc)}"
        raise InputError(f"cannot be read as a PyTorch state_dict ({reason})", path) from None
    # Training scripts often wrap the state_dict with their own bookkeeping.
    for key in ("state_dict", "model_state_dict", "model", "net"):
        if isinstance(obj, Mapping) and isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping) or not obj or not all(torch.is_tensor(v) for v in obj.values()):
        raise InputError("is not a state_dict (a mapping of parameter names to tensors)", path)
    return dict(obj)


def _align_state_dict(
    state: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
) -> tuple[dict[str, torch.Tensor], str, str]:
    """Rename ``state``'s keys to fit ``target``: drop a prefix (``module.``, a siamese
    wrapper's ``base.``) and/or add one (``features.`` for a bare conv trunk).

    Returns the renamed dict with the prefix dropped and the prefix added; picks the
    renaming that fits most tensors (name and shape).
    """
    if all(k in state and tuple(state[k].shape) == tuple(v.shape) for k, v in target.items()):
        return state, "", ""
    # Wrappers add a prefix of one or two components; a bare trunk lacks one.
    dropped = {""} | {".".join(k.split(".")[:n]) + "." for k in state for n in (1, 2) if k.count(".") >= n}
    added = {""} | {k.split(".")[0] + "." for k in target if "." in k}
    best = (-1, state, "", "")
    for drop in sorted(dropped, key=len):
        for add in sorted(added, key=len):
            renamed = {add + k[len(drop):]: v for k, v in state.items() if k.startswith(drop)}
            fits = sum(1 for k, v in renamed.items() if k in target and tuple(target[k].shape) == tuple(v.shape))
            if fits > best[0]:
                best = (fits, renamed, drop, add)
    return best[1], best[2], best[3]


def _load_state_file(skeleton: nn.Module, model: str, path: Path, nodes: list[str]) -> tuple[nn.Module, dict]:
    """The network with ``path``'s tensors; refuse (InputError naming the file) what does not fit.

    ``skeleton`` is the architecture on the meta device: a file that fits it whole
    is assigned without running the init; one that serves only the requested
    layers (a bare conv trunk) fills those, the rest stays zero.
    """
    state = _read_state_dict(path)
    target = skeleton.state_dict()
    renamed, dropped, added = _align_state_dict(state, target)
    missing = [k for k in target if k not in renamed]
    wrong = [
        f"{k} is {tuple(renamed[k].shape)}, {model} needs {tuple(target[k].shape)}"
        for k in target
        if k in renamed and tuple(renamed[k].shape) != tuple(target[k].shape)
    ]
    if wrong:
        raise InputError(f"does not fit {model}: {len(wrong)} tensor(s) of the wrong shape, e.g. {wrong[0]}", path)
    if len(missing) == len(target) or (missing and not _covers(missing, nodes)):
        unexpected = [k for k in state if k not in target]
        extra = f"; its keys look like {', '.join(unexpected[:2])}" if unexpected else ""
        raise InputError(
            f"does not fit {model}: {len(missing)} of {len(target)} tensors missing, e.g. {missing[0]}{extra}", path
        )
    loaded = [k for k in target if k in renamed]
    fitted = {k: renamed[k].to(target[k].dtype) for k in loaded}
    if missing:
        # Tensors the file lacks are zeros: _covers() made sure no requested layer reads them.
        net = skeleton.to_empty(device="cpu")
        with torch.no_grad():
            for t in list(net.parameters()) + list(net.buffers()):
                t.zero_()
        net.load_state_dict(fitted, strict=False)
    else:
        net = skeleton
        net.load_state_dict(fitted, assign=True)
        if any(t.is_meta for t in net.buffers()):  # non-persistent buffers are made by the init
            net = _build_seeded(model, 0)
            net.load_state_dict(fitted)
    info = {
        "kind": "file",
        "path": str(path.resolve()),
        "file_sha256": file_sha256(path),
        "state_dict_sha256": state_dict_sha256(net.state_dict(), loaded),
    }
    if dropped or added:
        info["renamed"] = {"dropped_prefix": dropped, "added_prefix": added}
    if missing:
        info["partial"] = (
            f"file holds {len(loaded)} of {len(target)} tensors; the requested layers use only those "
            "(the others are left at zero)"
        )
    ignored = len(state) - len(loaded)
    if ignored:
        info["ignored_tensors"] = ignored
    return net.eval(), info


def _build_seeded(model: str, seed: int) -> nn.Module:
    """The architecture with its own init after ``torch.manual_seed(seed)``, leaving the caller's RNG alone."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_architecture(model)[0].eval()


def _covers(missing: list[str], nodes: list[str]) -> bool:
    """True when no missing tensor belongs to a module that runs before the deepest node.

    Checked by prefix: a file with only the conv trunk (``features.*``) covers nodes
    inside ``features``, never ``classifier.*``.
    """
    missing_top = {k.split(".")[0] for k in missing}
    return all(node.split(".")[0] not in missing_top for node in nodes)


def load_weights(
    model: str,
    weights: str | Path,
    seed: int,
    skeleton: nn.Module,
    nodes: list[str],
    imagenet_url: str | None = None,
) -> tuple[nn.Module, dict]:
    """The network ``model`` with ``weights`` and what identifies them (``weights_info``).

    ``skeleton`` is the architecture on the meta device; ``nodes`` the graph nodes
    that will be read (a file may serve only those). ``weights="imagenet"`` downloads
    torchvision's file into the torch hub cache on first use (:func:`fetch_imagenet_file`),
    from ``imagenet_url`` when given instead of torchvision's URL (:func:`imagenet_file`).
    """
    weights_str = str(weights)
    if weights_str == "random":
        net = _build_seeded(model, seed)
        info = {"kind": "random", "seed": int(seed), "init": f"{type(net).__name__}'s own init after torch.manual_seed"}
        info["state_dict_sha256"] = state_dict_sha256(net.state_dict())
        return net, info
    if weights_str == "imagenet":
        found = imagenet_file(model, imagenet_url)
        net, info = _load_state_file(skeleton, model, fetch_imagenet_file(found), nodes)
        info.update(kind="imagenet", name=found.name)
        return net, info
    path = Path(weights_str)
    net, info = _load_state_file(skeleton, model, path, nodes)
    sidecar = read_sidecar(path)
    if sidecar is not None:
        info["sidecar"] = sidecar
    return net, info


def read_sidecar(path: str | Path) -> dict | None:
    """The sidecar of the weights file ``path``, or None: ``<stem>.json`` beside it whose ``"weights"`` is its name.

    Returned as ``{"path": the JSON file, "content": its object}``. A JSON file of the same stem that does not
    name the weights file (or is not a JSON object) is not a sidecar and is left alone.
    """
    path = Path(path)
    candidate = path.with_suffix(".json")
    if candidate == path or not candidate.is_file():
        return None
    try:
        content = json.loads(candidate.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(content, dict) or content.get("weights") != path.name:
        return None
    return {"path": str(candidate.resolve()), "content": content}


def sidecar_note(sidecar: Mapping, layers: list[str]) -> str:
    """One line: what the sidecar says was trained and what was not, and which of ``layers`` are untrained.

    The sidecar's ``trained`` and ``untrained`` texts are quoted; its ``untrained_layers`` (egomotion
    pretraining writes them) name the extracted layers whose features come from never-trained weights.
    """
    content = sidecar.get("content", {})
    name = Path(sidecar.get("path", "sidecar.json")).name
    said = "; ".join(f"{key}: {content[key]}" for key in ("trained", "untrained") if content.get(key))
    text = f"weights' sidecar {name} says {said}" if said else f"weights' sidecar {name} says nothing of training"
    untrained = [layer for layer in layers if layer in set(content.get("untrained_layers") or [])]
    if untrained:
        text += f" (so {', '.join(untrained)} here are features of untrained, random weights)"
    return text
