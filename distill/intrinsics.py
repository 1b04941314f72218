"""Intrinsics given alone (`--intrinsics`): a focal length in pixels of the original photos, a file holding a 3x3 K,
or `exif` (each photo's EXIF focal length and sensor size), carried through VGGT's preprocessing to the pixels the
model sees. The camera solver then uses them instead of the head's; the poses are still solved.

Spec words: "model" (the camera head's, the default), "true" (a dataset's own K: eval-geometry only), "exif", a
number (the focal length in px of the original photos; principal point at the image centre), or a path to a text
or .npy file with one 3x3 K (for every photo) or N of them (one per photo, in the order the frames are read).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .errors import DistillError

WORDS = ("model", "true", "exif")


class IntrinsicsError(DistillError):
    """An --intrinsics value that cannot be used (unreadable file, missing EXIF, bad numbers)."""


def parse_spec(spec: str | None) -> str | float | Path | None:
    """None or "model" -> None (the head's); "true", "exif" kept as words; a positive number -> float; else a path
    to an existing file."""
    if spec is None or spec == "model":
        return None
    if spec in WORDS:
        return spec
    try:
        f = float(spec)
    except ValueError:
        p = Path(spec)
        if not p.is_file():
            raise IntrinsicsError(f"--intrinsics {spec}: neither {', '.join(WORDS)}, a focal length in pixels, nor an "
                                  "existing file holding a 3x3 K") from None
        return p
    if not np.isfinite(f) or f <= 0:
        raise IntrinsicsError(f"--intrinsics {spec}: a focal length must be a positive number of pixels")
    return f


def _centred(f: float, h: int, w: int) -> torch.Tensor:
    return torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def read_k_file(path: Path, count: int) -> torch.Tensor:
    """One 3x3 K for every frame, or `count` of them: [count, 3, 3] float64, checked (finite, fx, fy > 0, a last
    row 0 0 1)."""
    try:
        a = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise IntrinsicsError(f"--intrinsics {path}: unreadable ({str(exc).splitlines()[0]}); write 3 rows of 3 "
                              "numbers per K") from None
    a = np.asarray(a, dtype=np.float64)
    if a.size == 9:
        a = np.repeat(a.reshape(1, 3, 3), count, 0)
    elif a.size == 9 * count:
        a = a.reshape(count, 3, 3)
    else:
        raise IntrinsicsError(f"--intrinsics {path}: holds {a.size} numbers; write one 3x3 K (9 numbers) or one per "
                              f"frame ({count} x 9)")
    bad = [i for i in range(count) if not (np.isfinite(a[i]).all() and a[i, 0, 0] > 0 and a[i, 1, 1] > 0
                                           and np.allclose(a[i, 2], [0, 0, 1]))]
    if bad:
        raise IntrinsicsError(f"--intrinsics {path}: K number {bad[0]} is not an intrinsic matrix (finite, fx and fy "
                              "> 0, last row 0 0 1)")
    return torch.as_tensor(a)


def exif_focal_px(path: Path) -> float:
    """The focal length in pixels of photo `path` from its EXIF: FocalLength (mm) with FocalPlaneXResolution (the
    sensor's pixels per unit), or else FocalLengthIn35mmFilm against a 36 mm wide frame on the longer side."""
    from PIL import Image

    with Image.open(path) as im:
        exif = im.getexif()
        w, h = im.size
    sub = exif.get_ifd(0x8769) if exif else {}
    tags = {**dict(exif or {}), **dict(sub or {})}
    f_mm = tags.get(37386)                      # FocalLength
    res_x, unit = tags.get(41486), tags.get(41488, 2)  # FocalPlaneXResolution, FocalPlaneResolutionUnit
    f35 = tags.get(41989)                       # FocalLengthIn35mmFilm
    if f_mm and res_x and float(res_x) > 0 and float(f_mm) > 0:
        per_mm = float(res_x) / {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit), 25.4)
        return float(f_mm) * per_mm
    if f35 and float(f35) > 0:
        return float(f35) / 36.0 * max(w, h)
    raise IntrinsicsError(f"{path}: no EXIF focal length with a sensor size (FocalLength + FocalPlaneXResolution, or "
                          "FocalLengthIn35mmFilm); pass --intrinsics FOCAL_PX or a K file instead")


def frames_intrinsics(spec, paths: Sequence[Path | None], sizes: Sequence[tuple[int, int]], mode: str,
                      padded: tuple[int, int], final: tuple[int, int]) -> torch.Tensor:
    """K [S, 3, 3] float32 in pixels of the model's frames for parse_spec's `spec` (not None / "true"): frames of
    decoded `sizes` (height, width) read from `paths` (None for video frames: no EXIF), through
    model.preprocess_intrinsics (`mode`, the padding to `padded`) and the resize to `final` (both (H, W))."""
    from model.images import preprocess_intrinsics, scale_intrinsics

    S = len(sizes)
    if isinstance(spec, Path):
        Ks = list(read_k_file(spec, S))
    elif isinstance(spec, float):
        Ks = [_centred(spec, h, w) for h, w in sizes]
    elif spec == "exif":
        Ks = []
        for p, (h, w) in zip(paths, sizes):
            if p is None:
                raise IntrinsicsError("--intrinsics exif: video frames carry no EXIF; pass --intrinsics FOCAL_PX")
            Ks.append(_centred(exif_focal_px(p), h, w))
    else:
        raise IntrinsicsError(f"--intrinsics {spec}: only eval-geometry takes 'true' (the dataset's own K)")
    out = []
    for K, (h, w) in zip(Ks, sizes):
        K, _ = preprocess_intrinsics(K.clone(), h, w, mode, padded)
        if tuple(final) != tuple(padded):
            K = scale_intrinsics(K, final[1] / padded[1], final[0] / padded[0])
        out.append(K.float())
    return torch.stack(out)
