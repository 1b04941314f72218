"""Lazy Mitsuba / Dr.Jit import: LLVM library choice, variant selection, thread count."""
from __future__ import annotations

import os

_LLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"


def modules():
    """(mitsuba, drjit), imported on first use. Dr.Jit aborts on LLVM 15 ('Cannot select: fminimum'), so
    DRJIT_LIBLLVM_PATH points at LLVM 19 when unset and that library exists (must happen before import)."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ and os.path.exists(_LLVM19):
        os.environ["DRJIT_LIBLLVM_PATH"] = _LLVM19
    import drjit as dr
    import mitsuba as mi
    return mi, dr


def default_variant() -> str:
    """'cuda_ad_rgb' when torch sees CUDA and Mitsuba ships that variant, else 'llvm_ad_rgb'."""
    import torch
    mi, _ = modules()
    if torch.cuda.is_available() and "cuda_ad_rgb" in mi.variants():
        return "cuda_ad_rgb"
    return "llvm_ad_rgb"


def use_variant(variant: str | None, threads: int | None):
    """Activate `variant` (default: default_variant()) and the thread count; returns (mi, dr)."""
    from .errors import RenderInputError
    mi, dr = modules()
    variant = variant or default_variant()
    if variant not in mi.variants():
        raise RenderInputError(f"MitsubaRenderer.variant: {variant!r} is not built; choose one of {mi.variants()}")
    if not variant.endswith("_ad_rgb"):
        raise RenderInputError(f"MitsubaRenderer.variant: need an autodiff RGB variant (*_ad_rgb), got {variant!r}")
    if mi.variant() != variant:
        mi.set_variant(variant)
    if threads is not None:
        if threads < 1:
            raise RenderInputError(f"MitsubaRenderer.threads: expected >= 1, got {threads}")
        if dr.thread_count() != threads:
            dr.set_thread_count(threads)
    from . import _mi_unlit
    _mi_unlit.register()
    return mi, dr


def active_variant() -> str | None:
    """The Mitsuba variant in use (None before Mitsuba was first imported by the renderers)."""
    import sys
    if "mitsuba" not in sys.modules:
        return None
    return sys.modules["mitsuba"].variant()
