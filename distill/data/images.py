"""Decoding image files as a photo viewer shows them: EXIF orientation applied, 16-bit and float images scaled
to [0, 1] (not clipped), FIFOs and decompression bombs refused before any pixel is decoded."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import DistillError
from ..fsio import regular_file

MAX_PIXELS = 100_000_000  # larger than any camera's photo (a 100 MP medium-format back); beyond: a bomb or a scan
_HIGH_DEPTH = ("I;16", "I;16B", "I;16L", "I;16N", "I", "F")


class ImageFileError(DistillError):
    """An image file that cannot be read: missing, not a regular file, corrupt, or too large to decode."""


def open_image(path, what: str = "image"):
    """The decoded PIL image of `path`, upright (EXIF orientation applied). High-bit-depth grey images ('I;16',
    'I', 'F') keep their mode (see `as_float`); every other image is 'RGB' or 'RGBA'. Refuses a non-regular file,
    an image of more than MAX_PIXELS pixels and an undecodable one with one line."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    p = regular_file(path, what)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # MAX_PIXELS decides, with a size
            with Image.open(p) as im:
                w, h = im.size
                if w * h > MAX_PIXELS:
                    raise ImageFileError(f"{p}: {w}x{h} pixels ({w * h / 1e6:.0f} MP) is more than the "
                                         f"{MAX_PIXELS // 1_000_000} MP an image may have (a decompression bomb or "
                                         "a scan); downscale it first")
                im.load()
                ImageOps.exif_transpose(im, in_place=True)
                out = im
    except ImageFileError:
        raise
    except Image.DecompressionBombError as exc:
        raise ImageFileError(f"{p}: refused as a decompression bomb ({exc}); downscale it first") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ImageFileError(f"{p}: unreadable or corrupt {what} ({type(exc).__name__}); replace it or remove "
                             "it") from None
    if out.mode in _HIGH_DEPTH or out.mode in ("RGB", "RGBA"):
        return out
    return out.convert("RGBA") if out.mode in ("RGBA", "LA", "P", "PA") else out.convert("RGB")


def _high_depth_grey(im) -> np.ndarray:
    """[H, W] float32 in [0, 1] of a 16-bit or float grey image: 16-bit divided by 65535, float clipped."""
    a = np.asarray(im)
    if im.mode == "F":
        return np.clip(np.nan_to_num(a.astype(np.float32)), 0, 1)
    return np.clip(a.astype(np.float32) / 65535.0, 0, 1)


def as_float(im, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """An image from open_image -> [H, W, 3] float32 in [0, 1]; RGBA composited on `background`."""
    if im.mode in _HIGH_DEPTH:
        return np.repeat(_high_depth_grey(im)[..., None], 3, -1)
    a = np.asarray(im, dtype=np.float32) / 255.0
    if im.mode == "RGBA":
        return a[..., :3] * a[..., 3:] + np.asarray(background, dtype=np.float32) * (1 - a[..., 3:])
    return a


def as_8bit(im):
    """An image from open_image as an 8-bit PIL image ('RGB' / 'RGBA'): 16-bit grey scaled (rounded), not clipped."""
    from PIL import Image

    if im.mode not in _HIGH_DEPTH:
        return im
    grey = (_high_depth_grey(im) * 255 + 0.5).astype(np.uint8)
    return Image.fromarray(grey).convert("RGB")


def read_photo(path: Path):
    """A photo as the 8-bit PIL image preprocessing takes (upright, 16-bit scaled)."""
    return as_8bit(open_image(path, "image"))
