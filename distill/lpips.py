"""LPIPS, the AlexNet variant v0.1 of Zhang et al. 2018 ("The Unreasonable Effectiveness of Deep Features as a
Perceptual Metric"), in plain torch from weight files on disk: nothing is downloaded, torchvision is not needed.

Two files, told apart by their keys (any names):
- the backbone: torchvision's ImageNet AlexNet state dict (`alexnet-owt-7be5be79.pth`, AlexNet_Weights.IMAGENET1K_V1):
  features.{0,3,6,8,10}.weight of shapes [64, 3, 11, 11], [192, 64, 5, 5], [384, 192, 3, 3], [256, 384, 3, 3],
  [256, 256, 3, 3] and their .bias [C]; classifier.* are ignored;
- the linear layers: the lpips package's `lpips/weights/v0.1/alex.pth`: lin{0..4}.model.1.weight [1, C, 1, 1] with
  C = 64, 192, 384, 256, 256.
find_weights looks, in order, at an explicit list (`distill eval --lpips-weights A,B`: files or folders), the
environment variable DISTILL_LPIPS_WEIGHTS (same form), and else at what is installed: torch hub's cache
(`<torch.hub.get_dir()>/checkpoints/alexnet-owt-7be5be79.pth`) and an installed lpips package's v0.1 alex.pth.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .errors import DistillError

ENV = "DISTILL_LPIPS_WEIGHTS"
BACKBONE_FILE = "alexnet-owt-7be5be79.pth"
# AlexNet's five convolutions: state-dict index, weight shape, stride, padding, max-pool (3, stride 2) before it
_CONVS = ((0, (64, 3, 11, 11), 4, 2, False), (3, (192, 64, 5, 5), 1, 2, True), (6, (384, 192, 3, 3), 1, 1, True),
          (8, (256, 384, 3, 3), 1, 1, False), (10, (256, 256, 3, 3), 1, 1, False))
CHANNELS = tuple(shape[0] for _, shape, *_ in _CONVS)
# the metric's input normalisation, applied to images mapped to [-1, 1]
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)
MIN_SIZE = 32  # smaller images vanish in AlexNet's strides and pools


class LpipsError(DistillError):
    """LPIPS weights that are missing, unreadable or of the wrong keys or shapes, or images it cannot score."""


def _load(path: Path) -> dict:
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load raises many types for a bad file
        raise LpipsError(f"{path}: unreadable LPIPS weight file ({type(exc).__name__}); pass a torch .pth state dict")
    if not isinstance(sd, dict):
        raise LpipsError(f"{path}: holds a {type(sd).__name__}, not a state dict; pass the .pth state dict itself")
    return sd


def _expect(sd: dict, key: str, shape: tuple, path: Path) -> Tensor:
    if key not in sd:
        what = "torchvision's AlexNet" if key.startswith("features") else "lpips v0.1 alex.pth"
        raise LpipsError(f"{path}: no key {key!r}; expected {what} weights (the files distill/lpips.py lists)")
    t = sd[key]
    if tuple(t.shape) != tuple(shape):
        raise LpipsError(f"{path}: {key} has shape {list(t.shape)}, expected {list(shape)}; "
                         "pass the AlexNet variant's weights")
    return t.detach().float()


class LPIPS(torch.nn.Module):
    """distance(a, b): a, b [N, 3, H, W] in [0, 1] (H, W >= 32) -> [N], 0 for equal images, larger = more different.

    Each of AlexNet's five ReLU outputs is unit-normalised along channels, the squared difference weighted per
    channel by the linear layer, averaged over the pixels, and the five layers summed. No gradients are needed for
    evaluation, but the module is differentiable."""

    def __init__(self, backbone: dict, linear: dict, backbone_path: Path = Path("backbone"),
                 linear_path: Path = Path("linear")):
        super().__init__()
        for k, (idx, shape, *_) in enumerate(_CONVS):
            self.register_buffer(f"w{k}", _expect(backbone, f"features.{idx}.weight", shape, backbone_path))
            self.register_buffer(f"b{k}", _expect(backbone, f"features.{idx}.bias", shape[:1], backbone_path))
            self.register_buffer(f"lin{k}", _expect(linear, f"lin{k}.model.1.weight", (1, shape[0], 1, 1),
                                                    linear_path))
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))

    @classmethod
    def from_files(cls, paths: Sequence[Path]) -> "LPIPS":
        """The two weight files (any order): the one with features.* keys is the backbone, lin0.* the linear."""
        backbone = linear = None
        for p in paths:
            sd = _load(Path(p))
            if "features.0.weight" in sd:
                backbone = (sd, Path(p))
            elif "lin0.model.1.weight" in sd:
                linear = (sd, Path(p))
            else:
                raise LpipsError(f"{p}: neither AlexNet (features.0.weight) nor lpips linear weights "
                                 "(lin0.model.1.weight); pass the files distill/lpips.py lists")
        for found, what in ((backbone, f"the torchvision AlexNet state dict ({BACKBONE_FILE})"),
                            (linear, "the lpips v0.1 linear weights (lpips/weights/v0.1/alex.pth)")):
            if found is None:
                raise LpipsError(f"LPIPS weights {', '.join(map(str, paths)) or '(none)'}: missing {what}; "
                                 "pass both files")
        return cls(backbone[0], linear[0], backbone[1], linear[1])

    def features(self, x: Tensor) -> list[Tensor]:
        """x [N, 3, H, W] in [0, 1] -> the five ReLU outputs [N, C_k, H_k, W_k]."""
        h = ((2 * x - 1) - self.shift) / self.scale
        out = []
        for k, (_, _, stride, pad, pool) in enumerate(_CONVS):
            if pool:
                h = F.max_pool2d(h, 3, 2)
            h = F.relu(F.conv2d(h, getattr(self, f"w{k}"), getattr(self, f"b{k}"), stride, pad))
            out.append(h)
        return out

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        if a.shape != b.shape or a.ndim != 4 or a.shape[1] != 3:
            raise LpipsError(f"images: expected two [N, 3, H, W] batches of one shape, got {list(a.shape)} and "
                             f"{list(b.shape)}")
        if min(a.shape[-2:]) < MIN_SIZE:
            raise LpipsError(f"images: {a.shape[-1]}x{a.shape[-2]} is below LPIPS's {MIN_SIZE} px; score larger "
                             "images")
        total = a.new_zeros(a.shape[0])
        for k, (fa, fb) in enumerate(zip(self.features(a.float()), self.features(b.float()))):
            na = fa / (fa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            nb = fb / (fb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + F.conv2d((na - nb) ** 2, getattr(self, f"lin{k}")).mean((1, 2, 3))
        return total

    distance = forward


def _files(spec: str) -> list[Path]:
    out = []
    for part in (s.strip() for s in spec.split(",") if s.strip()):
        p = Path(part).expanduser()
        if p.is_dir():
            out += sorted(p.glob("*.pth"))
        elif p.is_file():
            out.append(p)
        else:
            raise LpipsError(f"LPIPS weights {p}: no such file or folder; pass the two .pth files (or their folder)")
    return out


def _installed() -> list[Path]:
    found = [Path(torch.hub.get_dir()) / "checkpoints" / BACKBONE_FILE]
    spec = importlib.util.find_spec("lpips")  # finds the package without importing it (it imports torchvision)
    if spec is not None and spec.submodule_search_locations:
        found += [Path(d) / "weights" / "v0.1" / "alex.pth" for d in spec.submodule_search_locations]
    return [p for p in found if p.is_file()]


def find_weights(spec: str | None = None) -> list[Path] | None:
    """The LPIPS weight files: from `spec` ("A,B": files or folders), else $DISTILL_LPIPS_WEIGHTS, else the
    installed ones (torch hub's AlexNet and the lpips package's alex.pth, both needed); None when none is given or
    installed."""
    spec = spec or os.environ.get(ENV)
    if spec:
        return _files(spec)
    found = _installed()
    return found if len(found) == 2 else None


def load_lpips(spec: str | None = None) -> LPIPS | None:
    """LPIPS from find_weights(spec), in eval mode; None when no weights are available (the metric is absent)."""
    paths = find_weights(spec)
    return None if paths is None else LPIPS.from_files(paths).eval()
