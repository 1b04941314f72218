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
    p.add_argument("--renderer", choices=("plan", "mitsuba", "gl"), default="plan",
                   help="plan: the effect planner picks backend, integrator, max_depth and spp per scene (default)")
    p.add_argument("--effects", choices=("auto", "full"), default="auto",
                   help="full: path tracing with every effect, whatever the scene needs")
    p.add_argument("--noise-target", type=float, default=0.02, help="per-pixel noise std the planner aims for")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel with --renderer mitsuba")
    p.add_argument("--glossy", action="store_true", help="one glossy metal object per scene")
    p.add_argument("--glass", action="store_true", help="one glass object per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1 or args.views < 1:
        raise DistillError("--scenes and --views must be at least 1")
    if min(args.size) < 8:
        raise DistillError(f"--size: {args.size} is too small; use at least 8 x 8 pixels")
    from renderers import GLRenderer, MitsubaRenderer

    from ..data import make_scene, write_scene_dataset

    from renderers import plan

    fixed = {"mitsuba": lambda: MitsubaRenderer(spp=args.spp, seed=args.seed), "gl": GLRenderer}.get(args.renderer)
    if fixed is not None and args.effects == "full":
        raise DistillError("--effects full applies to --renderer plan; drop one of them")
    args.out.mkdir(parents=True, exist_ok=True)
    done = skipped = 0
    for i in tqdm(range(args.scenes), desc="render-dataset", unit="scene"):
        seed = args.seed + i
        out = args.out / f"scene_{seed:04d}"
        if out.exists() and (out / "transforms.json").exists() and not args.overwrite:
            skipped += 1
            continue
        proc = make_scene(seed, glossy=args.glossy, glass=args.glass)
        H, W = args.size
        cams = proc.orbit(args.views, W, H) if args.rig == "orbit" else proc.forward_facing(args.views, W, H)
        if fixed is None:
            p = plan(proc.scene, cams[0], noise_target=args.noise_target, effects=args.effects, seed=seed)
            renderer, how = p.renderer(seed=seed), p.explain()
        else:
            renderer, how = fixed(), args.renderer
        res = renderer.render(proc.scene, cams)
        write_scene_dataset(out, res.rgb, cams, res.depth, res.mask,
                            meta={"seed": seed, "shapes": proc.shapes, "renderer": how,
                                  "world": "z-up, metres"}, overwrite=True)
        done += 1
    print(f"render-dataset: {done} scenes written, {skipped} already there, in {args.out}")
    return 0
