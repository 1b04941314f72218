"""Shape and value checks at public boundaries (raise RenderInputError, never assert)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .errors import RenderInputError


def as_tensor(x, name: str, dtype=torch.float32) -> torch.Tensor:
    """Torch tensor of `dtype` from an array-like; keeps autograd history when `x` already is a tensor."""
    if isinstance(x, torch.Tensor):
        return x if x.dtype == dtype else x.to(dtype)
    try:
        return torch.as_tensor(np.asarray(x), dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise RenderInputError(f"{name}: cannot convert {type(x).__name__} to a {dtype} tensor ({exc})") from None


def check_shape(t: torch.Tensor, name: str, shape: Sequence[int | None], hint: str = "") -> None:
    """`shape` entries of None match any size."""
    ok = t.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise RenderInputError(f"{name}: expected shape {want}, got {list(t.shape)}" + (f"; {hint}" if hint else ""))


def check_finite(t: torch.Tensor, name: str) -> None:
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).sum())
        raise RenderInputError(f"{name}: {bad} non-finite values (NaN or inf); pass finite values only")
