"""Where the camera solver's wrong views go wrong, and whether the matches could have told. A probe for issue 24.

For every scene of a dataset the shipped model and match head solve the cameras as `distill eval-geometry` does
(the model's depth; its intrinsics, or the dataset's with `--intrinsics true`). Each view more than `--off-deg`
from the truth (its rotation relative to the first view) is a failure, and for each failure the script asks:
  turn       the correction that would fix it, C = R_solved^T R_true (a rotation of the world): its angle, and how
             far its axis is from the normal of the ground (the dominant plane of the first view's true points).
             A correction of about 90 or 180 degrees about the ground's normal is the symmetry of a square,
             checkered ground: the matches took one quarter of the board for another.
  support    of the matches between the first view and the failed one (both ways, the first view's predicted
             depth lifting its side): how many the solved pose explains within `--px`, and how many the best pose
             with the true rotation explains (its translation by RANSAC over pairs of matches, the rotation held).
             A true rotation that few matches support means no test on these matches can find it.
Run from the repository root:
  .venv/bin/python scripts/solver_failures.py --data data/eval_varied
  .venv/bin/python scripts/solver_failures.py --data data/eval_varied --intrinsics true --per-view
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import distill  # noqa: E402,F401 - the thread policy before torch works

F64 = torch.float64


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, in degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def rotation_axis(R: np.ndarray) -> np.ndarray:
    """The unit axis of a rotation (sign free at 180 degrees; any unit vector for the identity)."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.linalg.norm(w) > 1e-6:
        return w / np.linalg.norm(w)
    vals, vecs = np.linalg.eigh((R + R.T) / 2)   # a half turn: the axis is the eigenvector of eigenvalue 1
    return vecs[:, -1]


def plane_normal(X: np.ndarray, seed: int = 0, iters: int = 300, tol: float = 0.01) -> np.ndarray:
    """The unit normal of the dominant plane of points X [N, 3] (RANSAC, inliers within `tol` x their spread)."""
    rng = np.random.default_rng(seed)
    scale = tol * float(np.median(np.linalg.norm(X - np.median(X, 0), axis=1)))
    best, count = np.array([0.0, 0.0, 1.0]), -1
    for _ in range(iters):
        a, b, c = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n = n / np.linalg.norm(n)
        k = int((np.abs((X - a) @ n) < scale).sum())
        if k > count:
            best, count = n, k
    return best


def reprojected_px(R: np.ndarray, t: np.ndarray, xy: np.ndarray, X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N] px: how far camera (K, R, t) puts points X [N, 3] from their pixels xy [N, 2] (inf behind it)."""
    c = X @ R.T + t
    p = c[:, :2] / np.clip(c[:, 2:], 1e-12, None) * [K[0, 0], K[1, 1]] + K[:2, 2]
    return np.where(c[:, 2] > 0, np.linalg.norm(p - xy, axis=1), np.inf)


def best_translation_support(R: np.ndarray, xy: np.ndarray, X: np.ndarray, K: np.ndarray, px: float,
                             trials: int = 500, seed: int = 0) -> int:
    """The most of (xy, X) that one camera of rotation R explains within `px`: its translation from pairs of
    correspondences (each gives two linear equations in t), the best of `trials` (RANSAC), then refit on its
    inliers once."""
    if len(xy) < 2:
        return 0
    rng = np.random.default_rng(seed)
    Y = X @ R.T
    u = (xy[:, 0] - K[0, 2]) / K[0, 0]
    v = (xy[:, 1] - K[1, 2]) / K[1, 1]
    A = np.zeros((len(xy), 2, 3))
    A[:, 0, 0], A[:, 0, 2], A[:, 1, 1], A[:, 1, 2] = 1, -u, 1, -v
    b = np.stack([u * Y[:, 2] - Y[:, 0], v * Y[:, 2] - Y[:, 1]], 1)

    def fit(idx):
        return np.linalg.lstsq(A[idx].reshape(-1, 3), b[idx].reshape(-1), rcond=None)[0]

    best, best_in = 0, None
    for _ in range(trials):
        inl = reprojected_px(R, fit(rng.choice(len(xy), 2, replace=False)), xy, X, K) < px
        if inl.sum() > best:
            best, best_in = int(inl.sum()), inl
    if best_in is not None and best >= 2:
        best = max(best, int((reprojected_px(R, fit(np.nonzero(best_in)[0]), xy, X, K) < px).sum()))
    return best


def pair_correspondences(matches: dict, j: int, depth0: torch.Tensor, K0: torch.Tensor):
    """View j's pixels [N, 2] and the first view's points [N, 3] they see (its frame: the world), from the matches
    of (0, j) and (j, 0), the first view's predicted depth lifting its side."""
    xs, Xs = [], []
    for key, q_side in (((0, j), "i"), ((j, 0), "j")):
        m = matches.get(key)
        if m is None or not bool(m.visible.any()):
            continue
        ok = m.visible
        p0 = (m.xy_i if q_side == "i" else m.xy_j)[ok].to(F64)
        pj = (m.xy_j if q_side == "i" else m.xy_i)[ok].to(F64)
        u = p0[:, 0].round().long().clamp(0, depth0.shape[1] - 1)
        v = p0[:, 1].round().long().clamp(0, depth0.shape[0] - 1)
        z = depth0[v, u].to(F64)
        keep = z > 0
        X = torch.stack([(p0[:, 0] - K0[0, 2]) / K0[0, 0] * z, (p0[:, 1] - K0[1, 2]) / K0[1, 1] * z, z], -1)
        xs.append(pj[keep])
        Xs.append(X[keep])
    if not xs:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return torch.cat(xs).numpy(), torch.cat(Xs).numpy()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--intrinsics", choices=("predicted", "true"), default="predicted")
    p.add_argument("--max-scenes", type=int, default=0)
    p.add_argument("--off-deg", type=float, default=20.0, help="a view this far off the truth is a failure")
    p.add_argument("--px", type=float, default=2.0, help="the support's threshold (the solver's RANSAC's)")
    p.add_argument("--per-view", action="store_true", help="a line for every failed view")
    p.add_argument("--weights", type=Path, help="a model folder (default: the shipped weights)")
    a = p.parse_args(argv)

    from distill.camera_solver import SolverSettings, given_intrinsics_settings, match_views, solve_cameras
    from distill.correspondence import describe, load_matcher
    from distill.data import load_scenes, make_sample
    from distill.weights import from_pretrained, shipped_weights
    from model import decode_pose
    from model.nvs import VGGTNVS

    folder = a.weights or shipped_weights()[0]
    model = from_pretrained(VGGTNVS, folder).eval()
    matcher = load_matcher(folder, model.config)
    temperature = float(matcher.temperature.detach())
    st = SolverSettings() if a.intrinsics == "predicted" else given_intrinsics_settings()
    views = failed = 0
    rows = []
    for n, scene in enumerate(load_scenes(a.data, model.config.patch_size, a.max_scenes)):
        S = scene.images.shape[0]
        s = make_sample(scene, list(range(S)), S)
        h, w = s["images"].shape[-2:]
        with torch.no_grad():
            out = model(s["images"][None], heads={"camera", "depth"})
        E_head, K_head = decode_pose(out["pose_enc"].float(), (h, w))
        K = s["K"].float() if a.intrinsics == "true" else K_head[0]
        depth = out["depth"][0, ..., 0].float()
        desc = describe(model, matcher, s["images"])
        sol = solve_cameras(desc, depth, K, E_head[0], temperature, st)
        matches = match_views(desc, depth, temperature, st)
        E_true = s["cam_from_world"].to(F64).numpy()
        # the ground: the dominant plane of the first view's true points (its camera frame, the solver's world)
        d0 = s["depth"][0].to(F64)
        vv, uu = torch.nonzero(d0 > 0, as_tuple=True)
        Kt = s["K"][0].to(F64)
        X0 = torch.stack([(uu - Kt[0, 2]) / Kt[0, 0] * d0[vv, uu], (vv - Kt[1, 2]) / Kt[1, 1] * d0[vv, uu],
                          d0[vv, uu]], -1).numpy()
        normal = plane_normal(X0[:: max(1, len(X0) // 4000)])
        Es = sol.cam_from_world.to(F64).numpy()
        Kn = sol.K.to(F64).numpy()
        for j in range(1, S):
            views += 1
            R_true = E_true[j, :, :3] @ E_true[0, :, :3].T
            C = Es[j, :, :3].T @ R_true
            off = rotation_deg(C)
            if off <= a.off_deg:
                continue
            failed += 1
            axis_deg = math.degrees(math.acos(min(1.0, abs(float(rotation_axis(C) @ normal)))))
            xy, X = pair_correspondences(matches, j, depth[0] * float(sol.depth_scales[0]), sol.K[0].to(F64))
            solved = int((reprojected_px(Es[j, :, :3], Es[j, :, 3], xy, X, Kn[j]) < a.px).sum())
            true_rot = best_translation_support(R_true, xy, X, Kn[j], a.px, seed=j)
            rows.append((n, j, off, axis_deg, solved, true_rot, len(xy), sol.source[j]))
    print(f"{a.data}, intrinsics {a.intrinsics}: {failed} of {views} views more than {a.off_deg:g} deg off")
    if not rows:
        return 0
    off = np.array([r[2] for r in rows])
    axis = np.array([r[3] for r in rows])
    turn = (axis < 15) & ((np.abs(off - 90) < 20) | (off > 160))
    print("| failures | a quarter or half turn about the ground's normal | median support: solved pose | "
          "median support: true rotation | median matches with the first view |\n|---|---|---|---|---|")
    print(f"| {len(rows)} | {int(turn.sum())} | {np.median([r[4] for r in rows]):.0f} | "
          f"{np.median([r[5] for r in rows]):.0f} | {np.median([r[6] for r in rows]):.0f} |")
    if a.per_view:
        print("\n| scene | view | off (deg) | axis to the normal (deg) | support: solved | support: true rotation | "
              "matches | source |\n|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r[0]} | {r[1]} | {r[2]:.1f} | {r[3]:.1f} | {r[4]} | {r[5]} | {r[6]} | {r[7]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
