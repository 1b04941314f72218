"""Evaluate novel views on held-out scenes: one table of PSNR (whole image, visible, disoccluded, objects), SSIM,
LPIPS (with local weights: --lpips-weights), consistency PSNR and TSED against baselines.

Examples:
  distill eval --data data/eval --geometry oracle      # the shipped weights, the dataset's depth and cameras
  distill eval --data data/eval --geometry model       # the model's own geometry
  distill eval --data data/eval --geometry depth       # the model's depth in the dataset's cameras (and `cameras`:
                                                       # the dataset's depth in the model's cameras)
  distill eval --data data/eval --geometry oracle --source-views 1   # one photo in
  distill eval --weights runs/tiny_nvs/model --data data/eval --geometry oracle --out out/eval.json
Methods: the model's generated views (and, for a model with nvs_warp, its generated colour before the blend:
generator_only), the teacher render alone (the reprojection of the geometry into the target camera), the nearest
source view warped by its depth, and with oracle geometry the sources sampled by the true target depth
(true_depth_warp, the ceiling of any warp). A model with nvs_condition=reprojection is given the teacher's
reprojection as input. visible / disoccluded: PSNR against the truth on the pixels the reprojection shows and
on the rest; objects: on the pixels of objects (procedural scenes: above the ground plane); SSIM: 11x11 Gaussian
window; consistency: against the teacher on its visible pixels (agreement with the geometry, not accuracy).
With --geometry oracle the teacher, the reprojection and the model's warp use the dataset's depth and cameras;
with model, the model's own (from the source views alone).
"""
from __future__ import annotations

import argparse
import sys
import json
from dataclasses import asdict
from pathlib import Path

from ..data.dataset import add_allow_outside
from ..errors import DistillError, MissingInputError
from ..fsio import atomic_text, guarded_output
from .options import choice, parse_list
from .reconstruct import resolve_device


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", type=Path, help="VGGTNVS weights (file or folder); default: the shipped tiny weights")
    p.add_argument("--config", default=None, help="model config name when the weights carry none, e.g. tiny (default: the weights' own)")
    p.add_argument("--data", type=Path, required=True, help="held-out scenes (distill render-dataset output)")
    p.add_argument("--source-views", type=int, default=4, help="source views per scene fed to the model")
    p.add_argument("--target-views", type=int, default=4, help="held-out views per scene the model renders")
    p.add_argument("--geometry", choices=("model", "depth", "cameras", "oracle"), default="model",
                   type=choice(("model", "depth", "cameras", "oracle"), {"predicted": "model"}, "--geometry"),
                   help="the teacher's geometry (and the cameras of an nvs_warp model's warp): model, the model's "
                        "prediction; oracle, the dataset's depth and cameras; or one of each, to see what each "
                        "costs: depth, the model's depth in the dataset's cameras (per-view scales fitted as the "
                        "demo's default does); cameras, the dataset's depth in the model's cameras")
    p.add_argument("--cameras", choices=("solved", "head"), default="solved",
                   help="with --geometry model: cameras solved from the match head's correspondences and the "
                        "depth (default; the camera head's when the weights have no match head) or the head's")
    p.add_argument("--match-weights", type=Path, default=None,
                   help="folder with match_head.safetensors (default: the weights' folder, else the shipped head)")
    p.add_argument("--target-frame", choices=("data", "scaled"), default="data",
                   help="the held-out targets' cameras as the dataset gives them (data: the first source's frame at "
                        "the data's scale), or scaled into the frame of the cameras the geometry carries by the "
                        "least-squares scale of their centres onto the true source centres (scaled: the alignment "
                        "pose-free view synthesis evaluates with; it uses the true source cameras)")
    p.add_argument("--max-scenes", type=int, default=0, help="0: every scene")
    p.add_argument("--seed", type=int, default=0, help="seed of the views' choice")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--lpips-weights", nargs="+", default=None, metavar="FILE",
                   help="LPIPS weight files or folders: torchvision's AlexNet state dict and lpips' v0.1 alex.pth "
                        "(default: $DISTILL_LPIPS_WEIGHTS, else installed copies; without them LPIPS is absent)")
    p.add_argument("--out", type=Path, default=None, help="also write the table as JSON here (default: only print)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    add_allow_outside(p)


def run(args: argparse.Namespace) -> int:
    if args.out is None:
        return _run(args)
    with guarded_output(args.out, (args.data, args.weights), overwrite=args.overwrite, command="eval", folder=False):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from model.nvs import VGGTNVS

    from ..evaluate import EvalSettings, evaluate
    from ..weights import from_pretrained, shipped_weights

    if args.max_scenes < 0:
        raise DistillError(f"--max-scenes: {args.max_scenes}; pass 0 (every scene) or a positive count")
    shipped = shipped_weights()
    weights = args.weights or (shipped[0] if shipped else None)
    if args.config is None and args.weights is None and shipped:
        args.config = shipped[1]
    if weights is None:
        raise DistillError("--weights: no weights given and none shipped; train some with `distill train`")
    if not Path(weights).exists():
        raise MissingInputError(f"--weights {weights}: no such file or folder")
    model = from_pretrained(VGGTNVS, weights, args.config)
    lpips = None if args.lpips_weights is None else ",".join(parse_list(args.lpips_weights, "--lpips-weights"))
    geometry = "predicted" if args.geometry == "model" else args.geometry  # distill.evaluate's word
    st = EvalSettings(args.source_views, args.target_views, geometry=geometry, seed=args.seed,
                      max_scenes=args.max_scenes, lpips_weights=lpips,
                      allow_outside=args.allow_outside, cameras=args.cameras, target_frame=args.target_frame)
    matcher = None
    if args.geometry in ("model", "depth", "cameras") and args.cameras == "solved":
        from ..correspondence import find_matcher
        matcher = find_matcher(model, weights, args.match_weights)
    table = evaluate(model, args.data, st, device=str(resolve_device(args.device)), matcher=matcher)
    print(table.markdown())
    if args.geometry == "depth":
        print("\ngeometry: the model's depth in the dataset's cameras (" + (
            "per-view scales fitted to the match head's correspondences under them)" if matcher is not None else
            "scaled to VGGT's normalisation)"))
    if args.geometry in ("model", "cameras"):
        print("\n" + ("depth: the dataset's; " if args.geometry == "cameras" else "") + "cameras: " + ("solved from the match head's correspondences and the predicted depth "
                               "(distill.camera_solver)" if matcher is not None else
                               "the camera head's" + (" (no match head for these weights)" if args.cameras == "solved"
                                                      else "")))
    if table.frame_scales:
        ks = sorted(table.frame_scales)
        print(f"\ntargets: scaled into the geometry's frame (--target-frame scaled; the scale of its cameras' centres "
              f"onto the true source centres: median {ks[len(ks) // 2]:.3f}, range {ks[0]:.3f}-{ks[-1]:.3f})")
    if args.out is not None:
        atomic_text(args.out, json.dumps({"settings": asdict(st), "weights": str(weights), "table": table.rows,
                                          "per_scene": table.per_scene, "frame_scales": table.frame_scales},
                                         indent=1))
    return 0
