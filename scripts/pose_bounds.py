"""What relative pose could a method reach from perfect correspondences? An upper-bound probe for issue 13.

For every pair of views (i, j) of every scene, the true correspondences are the centres of a grid of image cells
in view i (one per ViT patch: 14 px) lifted by the true depth and projected into view j by the true cameras, kept
where view j sees the same surface (its true depth agrees within 5 %). They are given to a pose solver either
exactly (sub-pixel) or rounded to the centre of the patch they fall in (what a patch-level matcher can say), with
the true intrinsics or the model's predicted ones, and the solver's relative pose is scored as distill.geometry_eval
scores cameras (pairwise rotation / translation-direction errors, AUC@5/15/30):
  essential  COLMAP's calibrated two-view estimator (pycolmap, LO-RANSAC on E, 4 px): no depth used;
  pnp        COLMAP's absolute pose (P3P LO-RANSAC + refinement, 4 px) from view i's depth (true or predicted).
A pair the solver cannot pose fails every threshold. Run from the repository root:
  .venv/bin/python scripts/pose_bounds.py --data data/eval_noise_arc90 --matches exact --intrinsics true
  .venv/bin/python scripts/pose_bounds.py --data data/eval_noise_arc90 --matches patch --intrinsics predicted \\
      --weights runs/tiny_nvs_cpu_geometry_arc/model
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import distill  # noqa: E402,F401 - the thread policy before torch works
from distill.data import load_scenes, make_sample  # noqa: E402
from distill.geometry_eval import pose_metrics, relative_pose_errors  # noqa: E402

F64 = torch.float64


def cell_centres(h: int, w: int, cell: int) -> torch.Tensor:
    gy, gx = torch.meshgrid(torch.arange(h // cell), torch.arange(w // cell), indexing="ij")
    return torch.stack([gx * cell + (cell - 1) / 2, gy * cell + (cell - 1) / 2], -1).reshape(-1, 2).to(F64)


def nearest(depth: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    u = xy[:, 0].round().long().clamp(0, depth.shape[1] - 1)
    v = xy[:, 1].round().long().clamp(0, depth.shape[0] - 1)
    return depth[v, u]


def lift(xy: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    return torch.stack([(xy[:, 0] - K[0, 2]) / K[0, 0] * z, (xy[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)


def true_matches(depth, K, E, i, j, cell, exact):
    """(x_i [M, 2], x_j [M, 2]) pixels: view i's cell centres and where view j sees the same points."""
    h, w = depth.shape[-2:]
    xi = cell_centres(h, w, cell)
    z = nearest(depth[i], xi)
    world = (lift(xi, z, K[i]) - E[i, :, 3]) @ E[i, :, :3]
    cam_j = world @ E[j, :, :3].T + E[j, :, 3]
    xj = torch.stack([K[j, 0, 0] * cam_j[:, 0] / cam_j[:, 2] + K[j, 0, 2],
                      K[j, 1, 1] * cam_j[:, 1] / cam_j[:, 2] + K[j, 1, 2]], -1)
    inside = (xj[:, 0] > -0.5) & (xj[:, 0] < w - 0.5) & (xj[:, 1] > -0.5) & (xj[:, 1] < h - 0.5)
    ok = (z > 0) & (cam_j[:, 2] > 0) & inside
    ok &= (nearest(depth[j], xj.nan_to_num(0)) - cam_j[:, 2]).abs() < 0.05 * cam_j[:, 2]
    xi, xj = xi[ok], xj[ok]
    if not exact:
        xj = torch.floor((xj + 0.5) / cell) * cell + (cell - 1) / 2
    return xi, xj


def colmap_camera(K, h, w):
    import pycolmap
    # COLMAP puts the first pixel's centre at 0.5, OpenCV (ours) at 0
    return pycolmap.Camera(model="PINHOLE", width=w, height=h,
                           params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5])


def solve(solver, xi, xj, Ki, Kj, depth_i, h, w):
    """cam_j_from_cam_i [3, 4] or None."""
    import pycolmap
    if len(xi) < 8:
        return None
    if solver == "essential":
        opt = pycolmap.TwoViewGeometryOptions()
        opt.compute_relative_pose, opt.min_num_inliers = True, 8
        opt.ransac.max_error = 4.0
        idx = np.repeat(np.arange(len(xi), dtype=np.uint32)[:, None], 2, 1)
        g = pycolmap.estimate_calibrated_two_view_geometry(colmap_camera(Ki, h, w), xi.numpy() + 0.5,
                                                           colmap_camera(Kj, h, w), xj.numpy() + 0.5, idx, opt)
        ok = g.cam2_from_cam1 is not None and len(g.inlier_matches) >= 8
        return g.cam2_from_cam1.matrix() if ok else None
    X = lift(xi, nearest(depth_i, xi), Ki)
    keep = X[:, 2] > 0
    opt = pycolmap.AbsolutePoseEstimationOptions()
    opt.ransac.max_error = 4.0
    r = pycolmap.estimate_and_refine_absolute_pose(xj[keep].numpy() + 0.5, X[keep].numpy(), colmap_camera(Kj, h, w),
                                                   opt)
    return None if r is None else r["cam_from_world"].matrix()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--matches", choices=("exact", "patch"), default="exact")
    p.add_argument("--intrinsics", choices=("true", "predicted"), default="true")
    p.add_argument("--solver", choices=("essential", "pnp"), default="essential")
    p.add_argument("--depth", choices=("true", "predicted"), default="true", help="pnp: whose depth lifts view i")
    p.add_argument("--weights", type=Path, help="the model whose intrinsics / depth are 'predicted' (a run's model/)")
    p.add_argument("--max-scenes", type=int, default=0)
    p.add_argument("--cell", type=int, default=14)
    a = p.parse_args()
    model = None
    if "predicted" in (a.intrinsics, a.depth if a.solver == "pnp" else None):
        if a.weights is None:
            p.error("--intrinsics/--depth predicted need --weights")
        from distill.config import load_config
        from distill.train import build_model
        run = a.weights.parent if a.weights.name == "model" else a.weights
        model = build_model(load_config(str(run / "config.yaml"), [f"model.init={a.weights}"])).eval()
    from model import decode_pose
    rot, trans = [], []
    for scene in load_scenes(a.data, a.cell, a.max_scenes):
        S = scene.images.shape[0]
        s = make_sample(scene, list(range(S)), S)
        h, w = s["images"].shape[-2:]
        depth, K, E = s["depth"].to(F64), s["K"].to(F64), s["cam_from_world"].to(F64)
        Kp, Dp = K, depth
        if model is not None:
            with torch.no_grad():
                out = model(s["images"][None], heads={"camera", "depth"})
            _, Kdec = decode_pose(out["pose_enc"][0].to(F64), (h, w))
            Kp = Kdec if a.intrinsics == "predicted" else K
            Dp = out["depth"][0, ..., 0].to(F64) if a.depth == "predicted" else depth
        for i in range(S):
            for j in range(i + 1, S):
                xi, xj = true_matches(depth, K, E, i, j, a.cell, a.matches == "exact")
                M = solve(a.solver, xi, xj, Kp[i], Kp[j], Dp[i], h, w)
                # scored as distill.geometry_eval scores a method's cameras: view i at the origin, view j at M
                # (NaN where the solver gave up, which fails every threshold)
                pred = torch.full((2, 3, 4), float("nan"), dtype=F64)
                pred[0] = torch.eye(3, 4, dtype=F64)
                if M is not None:
                    pred[1] = torch.as_tensor(M, dtype=F64)
                r, t = relative_pose_errors(pred, E[[i, j]])
                rot.append(r)
                trans.append(t)
    m = pose_metrics(torch.cat(rot), torch.cat(trans))
    print(f"{a.data} matches={a.matches} intrinsics={a.intrinsics} solver={a.solver}"
          + (f" depth={a.depth}" if a.solver == "pnp" else "") + f": {len(rot)} pairs")
    print("| RRA@15 | RTA@15 | AUC@5 | AUC@15 | AUC@30 |\n|---|---|---|---|---|")
    print("| " + " | ".join(f"{m[k]:.1f}" for k in ("rra15", "rta15", "auc5", "auc15", "auc30")) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
