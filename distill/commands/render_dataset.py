"""Render procedural scenes to nerfstudio-style datasets (transforms.json, PNG images, float32 depth, masks).

Example:
  distill render-dataset --scenes 4 --views 8 --size 128 128 --out data/train
Re-running skips scenes already written; --overwrite renders them again.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from ..errors import DistillError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", type=int, default=4, help="number of scenes (seeds seed .. seed+N-1)")
    p.add_argument("--views", type=int, default=8, help="views per scene")
    p.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    p.add_argument("--out", type=Path, required=True, help="output folder (one sub-folder per scene)")
    p.add_argument("--rig", choices=("orbit", "forward"), default="orbit")
    p.add_argument("--renderer", choices=("mitsuba", "gl"), default="mitsuba")
    p.add_argument("--spp", type=int, default=64, help="Mitsuba samples per pixel")
    p.add_argument("--glossy", action="store_true", help="one glossy metal object per scene")
    p.add_argument("--glass", action="store_true", help="one glass object per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")


def render_scene_views(proc, n_views: int, size, rig: str, renderer):
    """Render `n_views` views of a ProceduralScene; returns (RenderResult [N], Camera)."""
    H, W = size
    cams = proc.orbit(n_views, W, H) if rig == "orbit" else proc.forward_facing(n_views, W, H)
    return renderer.render(proc.scene, cams), cams


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1 or args.views < 1:
        raise DistillError("--scenes and --views must be at least 1")
    if min(args.size) < 8:
        raise DistillError(f"--size: {args.size} is too small; use at least 8 x 8 pixels")
    from renderers import GLRenderer, MitsubaRenderer

    from ..data import make_scene, write_scene_dataset

    renderer = MitsubaRenderer(spp=args.spp, seed=args.seed) if args.renderer == "mitsuba" else GLRenderer()
    args.out.mkdir(parents=True, exist_ok=True)
    done = skipped = 0
    for i in tqdm(range(args.scenes), desc="render-dataset", unit="scene"):
        seed = args.seed + i
        out = args.out / f"scene_{seed:04d}"
        if out.exists() and (out / "transforms.json").exists() and not args.overwrite:
            skipped += 1
            continue
        proc = make_scene(seed, glossy=args.glossy, glass=args.glass)
        res, cams = render_scene_views(proc, args.views, args.size, args.rig, renderer)
        write_scene_dataset(out, res.rgb, cams, res.depth, res.mask,
                            meta={"seed": seed, "shapes": proc.shapes, "renderer": args.renderer,
                                  "spp": args.spp, "world": "z-up, metres"}, overwrite=True)
        done += 1
    print(f"render-dataset: {done} scenes written, {skipped} already there, in {args.out}")
    return 0
