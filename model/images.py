"""Image preprocessing identical to the VGGT release's `load_and_preprocess_images` ("crop" and "pad" modes),
on decoded images (tensors or PIL-like images); the bicubic resize reproduces PIL's 8-bit arithmetic exactly."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

TARGET_SIZE = 518
_PRECISION_BITS = 22  # PIL's fixed-point precision for 8-bit resampling (32 - 8 - 2)
_STRIP_BYTES = 16 << 20  # decoded rows copied out of a PIL image per step


class ImageError(ValueError):
    """An image preprocessing cannot take (shape, dtype, aspect ratio, mode); the message says which and why."""


def _bicubic(x: Tensor) -> Tensor:
    """PIL's bicubic kernel (a = -0.5)."""
    a = -0.5
    x = x.abs()
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    far = (((x - 5) * x + 8) * x - 4) * a
    return torch.where(x < 1.0, near, torch.where(x < 2.0, far, torch.zeros_like(x)))


def _resample_weights(in_size: int, out_size: int) -> tuple[Tensor, Tensor]:
    """PIL's fixed-point bicubic taps mapping in_size samples to out_size: (first tap [out], int64 weights
    [out, taps]); output i reads inputs first[i] + 0..taps-1 (zero weights pad short rows)."""
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = 2.0 * filterscale
    taps = int(math.ceil(support)) * 2 + 1
    first = torch.zeros(out_size, dtype=torch.long)
    weights = torch.zeros(out_size, taps, dtype=torch.float64)
    for i in range(out_size):
        center = (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        x = torch.arange(lo, hi, dtype=torch.float64)
        w = _bicubic((x - center + 0.5) * (1.0 / filterscale))
        total = float(w.sum())
        first[i] = min(lo, in_size - taps) if in_size >= taps else 0
        offset = lo - int(first[i])
        weights[i, offset:offset + hi - lo] = w / total if total != 0.0 else w
    one = float(1 << _PRECISION_BITS)
    # C's (int) truncates toward zero after adding +-0.5: rounding half away from zero
    fixed = torch.where(weights < 0, torch.trunc(weights * one - 0.5), torch.trunc(weights * one + 0.5)).long()
    return first, fixed


def _resample_axis(img: Tensor, first: Tensor, weights: Tensor, dim: int) -> Tensor:
    """One 8-bit separable pass along `dim` (0 or 1) of a uint8 image [H, W, C], clipped and shifted as PIL does.

    Accumulates one tap at a time over blocks of the other axis, so the int64 memory is a few MB (not output x
    taps of the whole input); integer sums do not depend on their order, so this is PIL's arithmetic exactly."""
    other = 1 - dim
    step = max(1, _STRIP_BYTES // (8 * first.shape[0] * img.shape[2]))
    blocks = []
    for start in range(0, img.shape[other], step):
        x = img.narrow(other, start, min(step, img.shape[other] - start)).movedim(dim, -1)
        acc = torch.full((*x.shape[:-1], first.shape[0]), 1 << (_PRECISION_BITS - 1), dtype=torch.long)
        for t in range(weights.shape[1]):
            w = weights[:, t]
            if bool((w != 0).any()):
                acc += x[..., (first + t).clamp(max=x.shape[-1] - 1)].long() * w
        blocks.append(torch.clamp(acc >> _PRECISION_BITS, 0, 255).to(torch.uint8).movedim(-1, dim))
    return torch.cat(blocks, other)


def resize_bicubic_uint8(img: Tensor, height: int, width: int) -> Tensor:
    """PIL `Image.resize((width, height), BICUBIC)` of a uint8 image [H, W, C] -> [height, width, C].

    Bit for bit for the aspect-preserving resizes preprocessing makes (horizontal pass, then vertical, as
    Pillow's Resample.c). Pillow 13 runs the vertical pass first for some strongly anisotropic resizes; there
    the two can differ by a few levels.
    """
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img.clone()
    if w != width:
        img = _resample_axis(img, *_resample_weights(w, width), 1)
    if h != height:
        img = _resample_axis(img, *_resample_weights(h, height), 0)
    return img


def _is_pil(image) -> bool:
    return hasattr(image, "mode") and hasattr(image, "tobytes") and hasattr(image, "convert")


def _resized_rgb(image, height: int, width: int) -> Tensor:
    """resize_bicubic_uint8(to_rgb_uint8(image), height, width), for a PIL-like image a strip of rows at a time
    through the horizontal pass: the full-size RGB tensor is never made (same numbers: both steps are per row)."""
    if not _is_pil(image) or image.size[0] == width:
        return resize_bicubic_uint8(to_rgb_uint8(image), height, width)
    w, h = image.size
    first, weights = _resample_weights(w, width)
    rows = max(1, _STRIP_BYTES // (4 * w))
    img = torch.cat([_resample_axis(to_rgb_uint8(image.crop((0, y, w, min(h, y + rows)))), first, weights, 1)
                     for y in range(0, h, rows)])
    return img if h == height else _resample_axis(img, *_resample_weights(h, height), 0)


def _pil_to_uint8(image) -> Tensor:
    """A PIL-like image as uint8 [H, W, C] (RGBA kept, any other mode converted to RGB), copied out in strips of
    rows so that no second full-size copy of the decoded image is ever made."""
    mode = "RGBA" if image.mode == "RGBA" else "RGB"
    w, h = image.size
    c = len(mode)
    out = torch.empty(h, w, c, dtype=torch.uint8)
    rows = max(1, _STRIP_BYTES // max(1, w * c))
    for y in range(0, h, rows):
        strip = image.crop((0, y, w, min(h, y + rows)))
        if strip.mode != mode:
            strip = strip.convert(mode)
        out[y:y + strip.size[1]] = torch.frombuffer(bytearray(strip.tobytes()), dtype=torch.uint8).view(-1, w, c)
    return out


def _composite_on_white(rgba: Tensor) -> Tensor:
    """PIL `alpha_composite(white, img)` for uint8 [H, W, 4] -> [H, W, 3], PIL's integer rounding."""
    c = rgba[..., :3].long()
    a = rgba[..., 3:].long()
    tmp = 128 * (c * a + 255 * (255 - a)) + (0x80 << 7)
    out = (((tmp >> 8) + tmp) >> 8) >> 7
    return torch.where(a == 0, torch.full_like(c, 255), out).to(torch.uint8)


def to_rgb_uint8(image) -> Tensor:
    """A decoded image as uint8 RGB [H, W, 3], as the release converts it with PIL.

    Accepts a PIL-like image (an RGBA one is composited on white, any other mode converted to RGB), or a
    tensor [H, W] / [H, W, C] (C = 1 grey, 2 grey+alpha (alpha dropped, as PIL's LA -> RGB), 3 RGB,
    4 RGBA on white), uint8 or float in [0, 1] (rounded to 8 bits, as a PNG would store it).
    """
    if _is_pil(image):
        t = _pil_to_uint8(image)
    else:
        t = torch.as_tensor(image)
    if t.dim() == 2:
        t = t[..., None]
    if t.dim() != 3 or t.shape[-1] not in (1, 2, 3, 4) or t.shape[0] < 1 or t.shape[1] < 1:
        raise ImageError(f"image must have shape [H, W] or [H, W, C] with C in 1..4 (channels last), "
                         f"got {list(t.shape)}")
    if t.is_floating_point():
        t = (t.clamp(0, 1) * 255).round().to(torch.uint8)
    elif t.dtype != torch.uint8:
        raise ImageError(f"integer images must be uint8, got {t.dtype}")
    channels = t.shape[-1]
    if channels == 4:
        return _composite_on_white(t)
    if channels == 3:
        return t
    return t[..., :1].expand(-1, -1, 3).contiguous()


def _pad_white(img: Tensor, height: int, width: int) -> Tensor:
    dh, dw = height - img.shape[1], width - img.shape[2]
    if dh <= 0 and dw <= 0:
        return img
    top, left = dh // 2, dw // 2
    return F.pad(img, (left, dw - left, top, dh - top), value=1.0)


def _resized_size(h: int, w: int, mode: str) -> tuple[int, int]:
    if mode == "pad" and h > w:
        new_h, new_w = TARGET_SIZE, round(w * (TARGET_SIZE / h) / 14) * 14
    else:
        new_w, new_h = TARGET_SIZE, round(h * (TARGET_SIZE / w) / 14) * 14
    if new_h < 1 or new_w < 1:
        raise ImageError(f"image of {w}x{h} pixels is too elongated: it would resize to {new_w}x{new_h}")
    return new_h, new_w


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """K [..., 3, 3] (OpenCV, pixel centres at integers) of an image resized by sx, sy: a pixel u maps to
    (u + 0.5) s - 0.5. Returns a float64 copy."""
    K = K.clone().double()
    K[..., 0, 0] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def preprocess_intrinsics(K: Tensor, height: int, width: int, mode: str = "crop",
                          padded: tuple[int, int] | None = None) -> tuple[Tensor, tuple[int, int]]:
    """Where `preprocess_image` (then `preprocess_images`' padding to `padded` = (H, W)) moves pixels: the
    intrinsics K [..., 3, 3] of an image of height x width (OpenCV, pixel centres at integers) -> (K of the
    preprocessed frame, its (H, W) before the padding to `padded`). A resize by s maps u to (u + 0.5) s - 0.5;
    a crop or pad shifts the principal point."""
    if mode not in ("crop", "pad"):
        raise ImageError(f"mode must be 'crop' or 'pad', got {mode!r}")
    new_h, new_w = _resized_size(height, width, mode)
    K = scale_intrinsics(K, new_w / width, new_h / height)
    out_h, out_w = new_h, new_w
    if mode == "crop" and new_h > TARGET_SIZE:
        K[..., 1, 2] -= (new_h - TARGET_SIZE) // 2
        out_h = TARGET_SIZE
    if mode == "pad":
        K[..., 0, 2] += max(0, TARGET_SIZE - new_w) // 2
        K[..., 1, 2] += max(0, TARGET_SIZE - new_h) // 2
        out_h, out_w = max(TARGET_SIZE, new_h), max(TARGET_SIZE, new_w)
    if padded is not None:
        K[..., 0, 2] += max(0, padded[1] - out_w) // 2
        K[..., 1, 2] += max(0, padded[0] - out_h) // 2
    return K.float(), (out_h, out_w)


def preprocess_image(image, mode: str = "crop") -> Tensor:
    """One decoded image -> [3, H, W] float32 in [0, 1], as the release's loader.

    "crop": width 518, height round(h * 518 / w / 14) * 14, centre-cropped to 518 if taller.
    "pad": the longer side 518, the other rounded to a multiple of 14, padded with white to 518 x 518.
    Not differentiable (8-bit arithmetic).
    """
    if mode not in ("crop", "pad"):
        raise ImageError(f"mode must be 'crop' or 'pad', got {mode!r}")
    if _is_pil(image):
        w, h = image.size
    else:
        image = to_rgb_uint8(image)
        h, w = image.shape[:2]
    new_h, new_w = _resized_size(h, w, mode)
    out = _resized_rgb(image, new_h, new_w).permute(2, 0, 1).float() / 255.0
    if mode == "crop" and new_h > TARGET_SIZE:
        top = (new_h - TARGET_SIZE) // 2
        out = out[:, top:top + TARGET_SIZE]
    if mode == "pad":
        out = _pad_white(out, TARGET_SIZE, TARGET_SIZE)
    return out


def preprocess_images(images, mode: str = "crop") -> Tensor:
    """A sequence of decoded images (see `to_rgb_uint8`) -> [S, 3, H, W] float32 in [0, 1], ready for VGGT.

    Frames of different sizes are padded with white (centred) to the largest height and width, as the
    release does. File decoding is the caller's (e.g. `PIL.Image.open`); this package reads no image files.
    """
    images = list(images)
    if not images:
        raise ImageError("preprocess_images needs at least one image")
    frames = [preprocess_image(im, mode) for im in images]
    height = max(f.shape[1] for f in frames)
    width = max(f.shape[2] for f in frames)
    return torch.stack([_pad_white(f, height, width) for f in frames])
