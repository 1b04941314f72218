"""How exact must the geometry be for its reprojection to show the target view? An upper-bound probe for issue 24.

The generated views lean on the reprojection of the source depth into the target camera (distill.teacher.reproject,
what `distill eval` calls the teacher). This script takes each scene's *true* depth and cameras, drawn as
`distill eval` draws them (its seed, 4 sources and 4 held-out targets), and spoils one thing at a time by a
known amount:
  rotation  every source camera but the first turned about its own centre by exactly D degrees (random axes);
  depth     every source depth map times exp(sigma x a smooth random field) (a 4 x 4 Gaussian grid, bicubic):
            errors of the low frequency that a depth network makes, per view, unlike per-pixel noise;
  scale     the target cameras' translations times (1 + e): the sources' frame at a scale e off the targets'
            (the solved frame is the model's depth scale; a target given in the data's frame is that far off).
It prints PSNR against the true target images on the pixels the reprojection covers ("visible"). Errors of the
size the tiny model makes (solved rotations of a degree or two, depth AbsRel 0.05) then read off as the ceiling
of the reprojection with that geometry. Run from the repository root:
  .venv/bin/python scripts/reprojection_sensitivity.py --data data/eval
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import distill  # noqa: E402,F401 - the thread policy before torch works
from distill.data.sampling import collate, load_scenes, make_sample  # noqa: E402
from distill.losses import psnr  # noqa: E402
from distill.teacher import reproject  # noqa: E402

F64 = torch.float64


def eval_samples(data: Path, sources: int, targets: int, seed: int, max_scenes: int) -> list[dict]:
    """Each scene's views as distill.evaluate draws them (one scene index, then an order, from one generator)."""
    scenes = load_scenes(data, 14, max_scenes)
    g = torch.Generator().manual_seed(seed)
    out = []
    for sc in scenes:
        if sc.images.shape[0] < sources + targets:
            continue
        torch.randint(len(scenes), (1,), generator=g)
        views = torch.randperm(sc.images.shape[0], generator=g)[:sources + targets].tolist()
        out.append(collate([make_sample(sc, views, sources)], torch.device("cpu")))
    return out


def turned(E: torch.Tensor, deg: float, g: torch.Generator) -> torch.Tensor:
    """cam_from_world [B, S, 3, 4] with every camera but the first turned by exactly `deg` about its centre."""
    E = E.to(F64).clone()
    n = E.shape[1] - 1
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=1)
    k = torch.zeros(n, 3, 3, dtype=F64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    a = math.radians(deg)
    R = torch.eye(3, dtype=F64) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    E[0, 1:, :, :3] = R @ E[0, 1:, :, :3]
    E[0, 1:, :, 3] = (R @ E[0, 1:, :, 3:])[..., 0]
    return E.float()


def smooth_field(shape: tuple[int, ...], sigma: float, g: torch.Generator) -> torch.Tensor:
    """exp(sigma x a smooth field of unit spread) of `shape` [B, S, H, W]."""
    B, S, H, W = shape
    f = torch.randn(B * S, 1, 4, 4, generator=g)
    f = torch.nn.functional.interpolate(f, size=(H, W), mode="bicubic", align_corners=False).view(B, S, H, W)
    return torch.exp(sigma * f / f.flatten(1).std(1).clamp_min(1e-6)[:, None, None, None])


def visible_psnr(b: dict, depth: torch.Tensor, E: torch.Tensor, target_E: torch.Tensor) -> float:
    r = reproject(b["images"], depth, b["K"], E, b["target_K"], target_E)
    return float(psnr(r.rgb[0].float(), b["target_images"][0].float(), r.valid[0]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sources", type=int, default=4)
    ap.add_argument("--targets", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0, help="distill eval's --seed (the views drawn)")
    ap.add_argument("--max-scenes", type=int, default=0)
    ap.add_argument("--rotation-deg", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    ap.add_argument("--depth-sigma", type=float, nargs="+", default=[0.01, 0.02, 0.05, 0.1])
    ap.add_argument("--scale-error", type=float, nargs="+", default=[0.02, 0.05, 0.1])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    samples = eval_samples(args.data, args.sources, args.targets, args.seed, args.max_scenes)
    if not samples:
        print(f"--data {args.data}: no scene with {args.sources + args.targets} views", file=sys.stderr)
        return 2
    g = torch.Generator().manual_seed(1)
    rows = [("none (the true geometry)", [visible_psnr(b, b["depth"], b["cam_from_world"],
                                                       b["target_cam_from_world"]) for b in samples])]
    for deg in args.rotation_deg:
        rows.append((f"sources turned {deg:g} deg", [visible_psnr(b, b["depth"], turned(b["cam_from_world"], deg, g),
                                                                   b["target_cam_from_world"]) for b in samples]))
    for sig in args.depth_sigma:
        rows.append((f"depth x exp(smooth field, sigma {sig:g})",
                     [visible_psnr(b, b["depth"] * smooth_field(tuple(b["depth"].shape), sig, g), b["cam_from_world"],
                                   b["target_cam_from_world"]) for b in samples]))
    for e in args.scale_error:
        vals = []
        for b in samples:
            tE = b["target_cam_from_world"].clone()
            tE[..., 3] *= 1 + e
            vals.append(visible_psnr(b, b["depth"], b["cam_from_world"], tE))
        rows.append((f"target translations x {1 + e:g}", vals))
    print(f"the reprojection of the true geometry, one error at a time: {args.data}, {len(samples)} scene(s), "
          f"{args.sources} sources and {args.targets} targets drawn as `distill eval --seed {args.seed}` draws them\n")
    print("| error | PSNR on the visible pixels (dB) |\n|---|---|")
    for name, vals in rows:
        print(f"| {name} | {sum(vals) / len(vals):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
