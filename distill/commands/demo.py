"""Render a procedural scene from several cameras with both backends and write the images and a side-by-side PNG.

Example:
  distill demo                      # writes out/demo/
  distill demo --views 6 --size 192 --spp 64 --out out/demo --overwrite
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from ..errors import DistillError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--seed", type=int, default=0, help="procedural scene seed")
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--size", type=int, default=160, help="image size (square)")
    p.add_argument("--spp", type=int, default=32, help="Mitsuba samples per pixel")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def _png(path: Path, img: torch.Tensor) -> None:
    Image.fromarray((img.detach().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)).save(path)


def depth_to_rgb(depth: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """depth [H, W] -> [H, W, 3] grey ramp (near bright), black where depth == 0."""
    d = ((hi - depth) / max(hi - lo, 1e-6)).clamp(0, 1) * 0.85 + 0.15
    return torch.where((depth > 0)[..., None], d[..., None].expand(*depth.shape, 3), torch.zeros(3))


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = ((a - b) ** 2).mean().clamp_min(1e-12)
    return float(-10 * torch.log10(mse))


def run(args: argparse.Namespace) -> int:
    if args.views < 1 or args.size < 16:
        raise DistillError("--views must be >= 1 and --size >= 16")
    out: Path = args.out
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    from renderers import GLRenderer, MitsubaRenderer

    from ..data import make_scene

    proc = make_scene(args.seed)
    cams = proc.orbit(args.views, args.size, args.size)
    t0 = time.perf_counter()
    gl = GLRenderer().render(proc.scene, cams)
    t_gl = time.perf_counter() - t0
    mi_r = MitsubaRenderer(spp=args.spp, seed=args.seed)
    mi_frames, t_mi = [], 0.0
    for i in tqdm(range(args.views), desc="mitsuba", unit="view"):
        t0 = time.perf_counter()
        mi_frames.append(mi_r.render(proc.scene, cams[i]))
        t_mi += time.perf_counter() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        rows, metrics = [], []
        for i, m in enumerate(mi_frames):
            g = gl[i]
            _png(tmp / f"gl_{i:02d}.png", g.rgb)
            _png(tmp / f"mitsuba_{i:02d}.png", m.rgb)
            both = g.mask & m.mask
            valid = g.depth[both]
            lo, hi = (float(valid.min()), float(valid.max())) if valid.numel() else (0.0, 1.0)
            rows.append(torch.cat([g.rgb, m.rgb, depth_to_rgb(g.depth, lo, hi), depth_to_rgb(m.depth, lo, hi)], 1))
            rel = ((g.depth - m.depth).abs() / m.depth.clamp_min(1e-6))[both]
            inter, union = both.sum().item(), (g.mask | m.mask).sum().item()
            metrics.append({"view": i, "mask_iou": inter / max(union, 1),
                            "depth_rel_err_median": float(rel.median()) if rel.numel() else 0.0,
                            "rgb_psnr_gl_vs_mitsuba": psnr(g.rgb, m.rgb)})
        _png(tmp / "side_by_side.png", torch.cat(rows, 0))
        summary = {"scene_seed": args.seed, "shapes": proc.shapes, "views": args.views, "size": args.size,
                   "spp": args.spp, "seconds_gl_total": t_gl, "seconds_mitsuba_total": t_mi, "per_view": metrics}
        (tmp / "metrics.json").write_text(json.dumps(summary, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"demo: {args.views} views of scene {args.seed} ({', '.join(proc.shapes)}) -> {out}/side_by_side.png")
    print(f"demo: GL {1000 * t_gl / args.views:.1f} ms/view, Mitsuba {1000 * t_mi / args.views:.0f} ms/view "
          f"at {args.spp} spp; columns: GL rgb | Mitsuba rgb | GL depth | Mitsuba depth")
    return 0
