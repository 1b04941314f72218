"""Cameras solved from the model's own correspondences and depth, not regressed: the camera solver.

Stages (each timed; `SolvedCameras.stages` holds what each cost and how many views it posed):

1. **head**: the camera head's poses and intrinsics (or the intrinsics given), the initialisation and the fallback.
2. **match**: the match head's descriptors matched between every pair of views
   (distill.correspondence.match_views_batched, coarse to fine; grid queries where the predicted depth is valid,
   kept where the cycle check passes).
3. **pnp**: each view posed by PnP-RANSAC (COLMAP's P3P LO-RANSAC and refinement, pycolmap) against the 3D points
   that the already posed views' predicted depth lifts (view 0 first, then the view with the most matches to the
   posed ones); a view with too few inliers keeps the head's pose (named in `fallback`).
4. **ba**: bundle adjustment in two steps (`bundle`): first anchored in the predicted depth (each pose, focal
   length and per-view depth scale, and each track's depth along its anchor ray under a prior, `ray_sigma`;
   LM on the Schur complement of the tracks, here), then COLMAP's (pycolmap; Cauchy loss) of every pose but the first
   and free track points (the focal lengths as the first found: `points_focal`), started from the first; observations that
   reproject worse than `max_error_px` after PnP are left out. The result is brought back to the predicted
   depth's scale (the median ratio of the predicted to the solved depth of the track points in their query
   views), so that cameras and depth stay in one frame.

World = the first camera, at the scale of the predicted depth (VGGT's). Pixels are OpenCV's (first centre at 0);
COLMAP's are offset by 0.5 where they cross. Not differentiable: the solved cameras are constants for what follows.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .correspondence import (PairMatches, match_near, match_pair, match_views_batched, pixel_grid,
                             second_best_ratio)
from .errors import DistillError

F64 = torch.float64


class SolverError(DistillError):
    """Input the camera solver cannot use (shapes, a single view, no valid depth)."""


@dataclass(frozen=True)
class SolverSettings:
    grid_step: int = 0          # query pixels every `grid_step` px of each view (where the depth is valid);
    #                             0: about `queries` a view (every 4 px at 126², 6 at 168², 16 at 518 x 392)
    queries: int = 1000
    # the matcher's exhaustive search runs on descriptors pooled by `coarse`, then over the full-resolution pixels
    # of the winning cell and `margin` around it. Measured on 36 validation scenes (data/val_* and data/tune_*):
    # AUC@30 32.2 at (4, 1) against 32.5 at (2, 1), 31.0 at (4, 2) and 31.7 at (3, 1), all within the scene-to-scene
    # spread, for a match stage of 0.75 s against 2.4 s (8 views of 126², one thread)
    coarse: int = 4
    margin: int = 1
    both_ways: bool = True      # match every ordered pair (queries in both views); False: pairs i < j only
    #                             (measured on 12 validation scenes: AUC@30 29.5 / 38.6 / 22.0 against 28.7 / 33.6 /
    #                             16.2 one way, for 1.5x the time)
    cycle_px: float = 2.0       # a match is kept when matching back lands within this many px of the query
    min_score: float = 0.5      # ... and its cosine similarity is at least this
    # ... and it passes the ratio test (correspondence.second_best_ratio): the best similarity more than
    # `ratio_cells` cells of `ratio_coarse` px away is under `max_ratio` times the match's (1: no test). The cycle
    # check misses the rivals of a repeated texture. Measured on the 36 validation scenes (the round-5 head, this
    # solver otherwise; AUC@30 m30 / m90 / varied): no test 56.9 / 60.5 / 42.1, 0.98: 70.5 / 71.3 / 51.6, 0.95:
    # 67.4 / 74.1 / 51.2, 0.9: 65.4 / 71.0 / 2.0 (too few matches left: the views fall back to the head). On the
    # varied split's checkerboards 33 % of the cycle-checked matches are within 4 px of the truth, 47 % of those
    # under 0.98 (67 % of the right ones kept); on m30 67 % and 80 % (95 % kept)
    max_ratio: float = 0.98
    ratio_coarse: int = 4
    ratio_cells: int = 2
    ransac_px: float = 2.0      # PnP-RANSAC inlier threshold in px (at the images' size)
    min_inliers: int = 30       # a view with fewer PnP inliers keeps the head's pose
    bundle_adjust: bool = True  # stage 4
    refine_focal: bool = True   # BA refines each view's focal length (principal point fixed at the centre)
    max_error_px: float = 6.0   # observations reprojecting worse after PnP stay out of BA
    ba_iterations: int = 30       # the depth-anchored BA's LM iterations
    # the points BA keeps the focal lengths the depth-anchored BA found: free points, poses and focals together
    # have a focal-depth direction that the reprojection barely sees, and Ceres follows it (exact depth and
    # matches: 0.06 deg after the first BA, 0.6 / 1.9 deg after 10 / 30 iterations with free focals, 0.13 deg with
    # them fixed). With free focals and 10 iterations the validation scenes scored 44.4 against 41.0, an early stop
    # on a drift; not taken
    points_focal: bool = False
    points_iterations: int = 15   # the points BA's Ceres iterations (30: AUC@30 41.0 against 39.6, for 0.2 s more)
    max_ba_points: int = 3000     # the points BA on at most this many tracks (a seeded subsample; 3000 measured
    #                               as all of them at 8 views of 126-168 px)
    # "depth": BA anchored in the predicted depth (poses, focals, depth scales); "points": COLMAP's BA of poses
    # and free track points (pycolmap; focals with points_focal); "depth+points": the first, then the second from
    # its cameras. The points free the matches from the predicted depth's shape errors: with the learned matches,
    # true depth takes AUC@30 from 32 to 69 (and to 91 with the true intrinsics). Measured on 36 validation scenes
    # (data/val_*, data/tune_*; m30 / m90 / varied; the round-3 match head): depth 33.9 / 29.1 / 37.3,
    # depth+points 39.7 / 38.6 / 44.7
    bundle: str = "depth+points"
    depth_weight: float = 10.0  # depth-anchored BA: weight of the log depth ratio against one px of reprojection
    max_observations: int = 5000  # depth-anchored BA on at most this many matches (seeded subsample; 8000: AUC@30
    #                               64.5 against 65.0 on the validation scenes, 0.1-0.2 s more)
    focal_sigma: float = 0.2      # depth-anchored BA: the focal prior's scale (log f: 0.2 = 20 %) ...
    focal_prior_obs: float = 100.0  # ... weighted as this many observations of one px
    # a rival PnP hypothesis (see _pnp): as strong as `rival_share` of the first, `rival_deg` or more away, found in
    # `rival_trials` trials; the pose with more inliers off the dominant plane (farther than `rival_plane` x the
    # points' spread) wins; rival_share 0: off (the default). Measured on the 36 validation scenes (AUC@30 m30 /
    # m90 / varied / mean): off 71.9 / 71.0 / 49.7 / 64.2, at 0.5 71.9 / 72.4 / 53.8 / 66.0 (on the varied split's
    # checkerboards 16 of 84 views had a rival, 9 switched); but held out (distill eval-geometry, arc30 / arc90 /
    # varied / ring) off 68.4 / 61.1 / 27.1 / 59.6, at 0.5 68.4 / 56.3 / 29.4 / 58.1, for 0.15 s more: left off.
    # Without the angle test (any second hypothesis, mostly the first one again a few px off) m30 fell to 69.0;
    # the rival and plane on the PnP subsample alone: 51.0 on the varied split
    rival_share: float = 0.0
    rival_deg: float = 20.0
    rival_trials: int = 300
    rival_plane: float = 0.02
    ransac_trials: int = 1000   # PnP-RANSAC's most trials (COLMAP's default 10,000 is minutes over 8 views). With
    #                             the ratio test's cleaner matches 1000 scored 64.2 against 65.0 at 2000 on the
    #                             validation scenes (m30 71.9 / 71.1, m90 71.0 / 73.2, varied 49.7 / 50.6: within
    #                             the spread between scenes), for a PnP stage of 0.33 s against 0.52 s
    max_points: int = 1500      # PnP-RANSAC on at most this many 2D-3D correspondences (a seeded subsample;
    #                             2000: AUC@30 39.6 against 39.8 on the validation scenes, 0.25 s more)
    seed: int = 0
    # guided re-matching rounds after PnP, each a window radius in px followed by BA; off: with the learned matches
    # it locks in the PnP poses' errors (AUC@30 18.9 / 25.8 / 11.7 with (6, 3) against 28.7 / 33.6 / 16.2 without,
    # on the validation scenes), though with exact matches it helps (78.8 against 67.8 on the varied split)
    guided: tuple[int, ...] = ()
    # the optional last stage: each posed view's pose refined against the other views' depth meshes rendered at it
    # (distill.pose_refine; needs the images). Off: on the predicted depth it moves the cameras away from the truth
    # (measured on validation scenes, see pose_refine's docstring); with exact depth it recovers a view to 0.05 deg
    render_refine: bool = False
    # depth-anchored BA: each track's depth free along its anchor ray (one log-depth offset a track, under a prior
    # of this scale: 0.2 = 20 %), the cameras solved on the Schur complement of the tracks; 0: every track pinned
    # to the predicted depth (times its view's scale). The predicted depth's shape errors then bend the poses and
    # the focal lengths no more than the matches allow. Measured on the 36 validation scenes (data/val_*,
    # data/tune_*; the round-5 match head; AUC@30 m30 / m90 / varied / mean, mean |log f error| %):
    #   pinned (ray_sigma 0, focal_sigma 0.1, depth_weight 20)   46.3 / 46.6 / 43.2 / 45.3   10.6 / 12.9 / 11.3
    #   ray_sigma 0.02 / 0.05 / 0.2 / 0.5 / 1 (else as pinned)   mean 46.3 / 47.8 / 49.5 / 49.5 / 49.6
    #   ray_sigma 0.2, focal_sigma 0.2                           50.5 / 57.3 / 45.7 / 51.2
    #   ray_sigma 0.2, focal_sigma 0.2, depth_weight 10 (taken)  56.9 / 60.5 / 42.1 / 53.2    8.9 /  8.6 /  8.9
    #   ... depth_weight 7: 52.7; focal_sigma 0.4: 49.8; focal_prior_obs 30: 50.0; depth_weight 5 or 50 (focal
    #   0.1): 49.6 / 45.6; focal_sigma 0.2 with pinned tracks: 44.3; the points BA dropped ("depth"): 45.3;
    #   points_focal: 44.8
    ray_sigma: float = 0.2

    def __post_init__(self) -> None:
        if self.bundle not in ("depth", "points", "depth+points"):
            raise SolverError(f"bundle={self.bundle!r}: use 'depth', 'points' or 'depth+points'")
        if self.grid_step < 0 or self.queries < 16 or self.min_inliers < 4 or self.ransac_px <= 0 or self.max_error_px <= 0:
            raise SolverError("solver settings: grid_step >= 0, queries >= 16, min_inliers >= 4, ransac_px and "
                              "max_error_px > 0")
        if not 0 < self.max_ratio <= 1 or self.ratio_coarse < 1 or self.ratio_cells < 0:
            raise SolverError(f"solver settings: 0 < max_ratio <= 1, ratio_coarse >= 1, ratio_cells >= 0 (got "
                              f"{self.max_ratio}, {self.ratio_coarse}, {self.ratio_cells})")
        if self.ray_sigma < 0 or self.focal_sigma <= 0:
            raise SolverError(f"solver settings: ray_sigma >= 0 and focal_sigma > 0 (got {self.ray_sigma}, "
                              f"{self.focal_sigma})")
        if self.coarse < 1 or self.margin < 0:
            raise SolverError(f"solver settings: coarse >= 1 and margin >= 0 (got {self.coarse}, {self.margin})")

    def step_for(self, h: int, w: int) -> int:
        """The query grid's step for images of h x w."""
        return self.grid_step or max(3, round(math.sqrt(h * w / self.queries)))


@dataclass
class Stage:
    name: str
    seconds: float
    posed: int          # views whose pose this stage set (the reference view included)


@dataclass
class SolvedCameras:
    """K [S, 3, 3], cam_from_world [S, 3, 4] (fp32, world = the first camera, the depth's scale); `source` per view
    ("reference", "pnp", "ba", "render" where the render refinement moved it, or "head" where the solver fell
    back); `inliers` per view (PnP; 0 for the reference and fallbacks); `reprojection_px`: median reprojection
    error of the tracks after the last stage; `stages`: the timings; `warnings`: sentences on why the cameras may
    not be trusted."""
    K: Tensor
    cam_from_world: Tensor
    source: list[str]
    inliers: list[int]
    reprojection_px: float
    stages: list[Stage] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    tracks: int = 0
    head_disagreement_deg: float = float("nan")   # median rotation angle between the head's and the solved poses
    head_translation_disagreement_deg: float = float("nan")  # median pair translation-direction angle between them
    pnp_cam_from_world: Tensor | None = None      # the poses after the PnP stage (before BA), for the stage table
    # [S]: each view's predicted depth times this lies on the solved points (the reference view's is 1); the views
    # of VGGT's depth are consistent only up to a scale each (the tiny model's 22 % apart, median)
    depth_scales: Tensor | None = None
    #   not applied to the geometry's depth: measured with `distill eval --geometry model`, scaling it moves the
    #   generated views +0.4 dB on data/eval and -0.3 dB on data/eval_varied (consistency -0.7 / +1.3 dB)

    @property
    def solved(self) -> int:
        """Views posed by the solver (not by the head's fallback), the reference view included."""
        return sum(s != "head" for s in self.source)

    def summary(self) -> str:
        st = ", ".join(f"{s.name} {s.seconds:.2f} s ({s.posed} posed)" for s in self.stages)
        return (f"solved {self.solved} of {len(self.source)} views ({st}); median reprojection "
                f"{self.reprojection_px:.2f} px over {self.tracks} tracks")


def _colmap_camera(K: np.ndarray, w: int, h: int, camera_id: int = 0):
    import pycolmap
    return pycolmap.Camera(camera_id=camera_id, model="PINHOLE", width=w, height=h,
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])


def _bilinear(depth: Tensor, xy: Tensor) -> Tensor:
    """depth [H, W] at sub-pixel xy [N, 2], 0 where any of the four neighbours has no depth (edges of objects)."""
    h, w = depth.shape
    x0 = xy[:, 0].floor().long().clamp(0, w - 2)
    y0 = xy[:, 1].floor().long().clamp(0, h - 2)
    fx = (xy[:, 0] - x0).clamp(0, 1)
    fy = (xy[:, 1] - y0).clamp(0, 1)
    d00, d01 = depth[y0, x0], depth[y0, x0 + 1]
    d10, d11 = depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]
    ok = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    # neighbours on both sides of a depth edge would give a point in mid-air
    lo = torch.minimum(torch.minimum(d00, d01), torch.minimum(d10, d11))
    hi = torch.maximum(torch.maximum(d00, d01), torch.maximum(d10, d11))
    ok &= hi < 1.1 * lo
    d = (d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy + d11 * fx * fy)
    return torch.where(ok, d, torch.zeros_like(d))


def _lift(xy: Tensor, z: Tensor, K: Tensor, E: Tensor) -> Tensor:
    """Pixels xy [N, 2] at z-depth z [N] of a camera (K [3, 3], cam_from_world [3, 4]) -> world points [N, 3]."""
    cam = torch.stack([(xy[:, 0] - K[0, 2]) / K[0, 0] * z, (xy[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    return (cam - E[:, 3]) @ E[:, :3]


def _project(X: Tensor, K: Tensor, E: Tensor) -> tuple[Tensor, Tensor]:
    c = X @ E[:, :3].T + E[:, 3]
    z = c[:, 2]
    zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    return torch.stack([K[0, 0] * c[:, 0] / zs + K[0, 2], K[1, 1] * c[:, 1] / zs + K[1, 2]], -1), z


def match_views(descriptors: Tensor, depth: Tensor, temperature: float, st: SolverSettings) -> dict:
    """Matches of every pair i < j (every ordered pair with `both_ways`): {(i, j): PairMatches} for grid queries of
    view i where its depth is valid (correspondence.match_views_batched; match_pair's exhaustive search when
    `coarse` is 1)."""
    S, _, h, w = descriptors.shape
    grid = pixel_grid(h, w, st.step_for(h, w))
    u, v = grid[:, 0].long(), grid[:, 1].long()
    queries = [grid[depth[i, v, u] > 0] for i in range(S)]
    pairs = [(i, j) for i in range(S) for j in range(S) if i != j and (st.both_ways or i < j)]
    if st.coarse == 1:
        out = {(i, j): match_pair(descriptors[i], descriptors[j], queries[i], temperature, cycle_px=st.cycle_px,
                                  min_score=st.min_score) for i, j in pairs}
    else:
        out = match_views_batched(descriptors, queries, pairs, temperature, cycle_px=st.cycle_px,
                                  min_score=st.min_score, coarse=st.coarse, margin=st.margin)
    if st.max_ratio < 1:
        second_best_ratio(descriptors, out, coarse=st.ratio_coarse, cells=st.ratio_cells)
        for m in out.values():
            m.visible &= m.ratio < st.max_ratio
    return out


def guided_matches(descriptors: Tensor, depth: Tensor, K: Tensor, E: Tensor, temperature: float, window: int,
                   st: SolverSettings, views: set[int]) -> dict:
    """Every ordered pair (i, j) of posed `views` re-matched where the cameras K, E and view i's depth say each
    grid query lands in j (correspondence.match_near, within `window` px)."""
    S, _, h, w = descriptors.shape
    grid = pixel_grid(h, w, st.step_for(h, w))
    u, v = grid[:, 0].long(), grid[:, 1].long()
    out = {}
    for i in sorted(views):
        z = depth[i, v, u]
        q = grid[z > 0]
        X = _lift(q.to(F64), z[z > 0].to(F64), K[i], E[i])
        for j in sorted(views):
            if i == j:
                continue
            pred, zc = _project(X, K[j], E[j])
            pred = torch.where((zc > 0)[:, None], pred, torch.full_like(pred, float("nan")))
            out[(i, j)] = match_near(descriptors[i], descriptors[j], q, pred.float(), temperature, window=window,
                                     min_score=st.min_score)
    return out


def _pnp_once(xy: np.ndarray, X: np.ndarray, K: np.ndarray, w: int, h: int, st: SolverSettings, seed: int,
              trials: int):
    import pycolmap
    if len(xy) < 4:
        return None
    opt = pycolmap.AbsolutePoseEstimationOptions()
    opt.ransac.max_error = st.ransac_px
    opt.ransac.max_num_trials = trials
    opt.ransac.random_seed = seed
    r = pycolmap.estimate_and_refine_absolute_pose(xy + 0.5, X, _colmap_camera(K, w, h), opt)
    if r is None:
        return None
    return r["cam_from_world"].matrix(), int(np.asarray(r["inlier_mask"]).sum())


def _reprojection_px(E: np.ndarray, K: np.ndarray, xy: np.ndarray, X: np.ndarray) -> np.ndarray:
    c = X @ E[:, :3].T + E[:, 3]
    p = c[:, :2] / np.clip(c[:, 2:], 1e-12, None) * [K[0, 0], K[1, 1]] + K[:2, 2]
    return np.where(c[:, 2] > 0, np.linalg.norm(p - xy, axis=1), np.inf)


def _off_plane(X: np.ndarray, tol: float, seed: int, iters: int = 200) -> np.ndarray:
    """[N] bool: the points of X [N, 3] farther than `tol` x their median spread from the dominant plane (the plane
    through 3 of them with the most points within that distance, RANSAC)."""
    rng = np.random.default_rng(seed)
    scale = tol * float(np.median(np.linalg.norm(X - np.median(X, 0), axis=1)))
    best, count = np.zeros(len(X), bool), -1
    for _ in range(iters):
        a, b, c = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            continue
        off = np.abs((X - a) @ (n / norm)) > scale
        if int((~off).sum()) > count:
            count, best = int((~off).sum()), off
    return best


def _pnp(xy: np.ndarray, X: np.ndarray, K: np.ndarray, w: int, h: int, st: SolverSettings, seed: int):
    """PnP-RANSAC of one view (cam_from_world [3, 4], inliers), or None. With `rival_share`, a second hypothesis
    from the first one's outliers: where it is at least `rival_share` as strong and at least `rival_deg` away,
    the two are told apart by their inliers off the points' dominant plane (a repeated ground texture, such as a
    checkerboard's, is symmetric under a quarter turn: on the ground alone both poses explain the matches; what
    stands off it does not)."""
    if len(xy) < 4:
        return None

    def subsample(n: int, seed: int) -> np.ndarray:
        return (np.random.default_rng(seed).choice(n, st.max_points, replace=False) if n > st.max_points
                else np.arange(n))

    pick = subsample(len(xy), seed)
    r = _pnp_once(xy[pick], X[pick], K, w, h, st, seed, st.ransac_trials)
    if r is None or st.rival_share <= 0:
        return r
    # the rival and the comparison on every correspondence, not only the subsample
    e1 = _reprojection_px(r[0], K, xy, X)
    out = np.nonzero(e1 > st.ransac_px)[0]
    if len(out) < st.min_inliers:
        return r
    out = out[subsample(len(out), seed + 7919)]
    r2 = _pnp_once(xy[out], X[out], K, w, h, st, seed + 7919, st.rival_trials)
    if r2 is None or not np.isfinite(r2[0]).all():
        return r
    e2 = _reprojection_px(r2[0], K, xy, X)
    in1, in2 = e1 <= st.ransac_px, e2 <= st.ransac_px
    cos = (np.trace(r[0][:, :3].T @ r2[0][:, :3]) - 1) / 2
    if in2.sum() < st.rival_share * in1.sum() or math.degrees(math.acos(float(np.clip(cos, -1, 1)))) < st.rival_deg:
        return r
    off = _off_plane(X, st.rival_plane, seed)
    # the winner's inliers counted on the first subsample, as the first hypothesis' are
    return (r2[0], int(in2[pick].sum())) if (in2 & off).sum() > (in1 & off).sum() else r


def _correspondences_2d3d(j: int, posed: dict, matches: dict, depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """2D points of view j and the world points they see, from every posed view k: k's queries matched into j
    (lifted by k's depth at the query) and j's queries matched into k (lifted by k's depth at the match)."""
    xs, Xs = [], []
    for k, Ek in posed.items():
        m = matches.get((k, j))
        ok = m.visible if m is not None else torch.zeros(0, dtype=torch.bool)
        if ok.any():
            q = m.xy_i[ok]
            z = depth[k, q[:, 1].long(), q[:, 0].long()]
            xs.append(m.xy_j[ok])
            Xs.append(_lift(q, z, K[k], Ek))
        m = matches.get((j, k))
        ok = m.visible if m is not None else torch.zeros(0, dtype=torch.bool)
        if ok.any():
            z = _bilinear(depth[k], m.xy_j[ok])
            good = z > 0
            xs.append(m.xy_i[ok][good])
            Xs.append(_lift(m.xy_j[ok][good], z[good], K[k], Ek))
    if not xs:
        return torch.zeros(0, 2, dtype=F64), torch.zeros(0, 3, dtype=F64)
    return torch.cat(xs).to(F64), torch.cat(Xs).to(F64)


def _tracks(matches: dict, depth: Tensor, S: int) -> list[tuple[int, Tensor, list[tuple[int, Tensor]]]]:
    """One track per query pixel of view i that some other view matches: (i, query xy [N, 2], [(j, xy_j [N, 2] with
    NaN where j does not see it)])."""
    out = []
    for i in range(S):
        ms = [(j, matches[(i, j)]) for j in range(S) if (i, j) in matches]
        if not ms:
            continue
        q = ms[0][1].xy_i
        obs = []
        for j, m in ms:
            xy = m.xy_j.clone()
            xy[~m.visible] = float("nan")
            obs.append((j, xy))
        out.append((i, q, obs))
    return out


def _bundle_adjust(K: Tensor, E: Tensor, depth: Tensor, tracks, w: int, h: int, st: SolverSettings,
                   scales: Tensor | None = None, min_anchors: int = 20) -> tuple[Tensor, Tensor, float, int, Tensor]:
    """COLMAP's bundle adjustment of E (all but view 0), the track points and (refine_focal) each focal length,
    the points lifted from the depth times `scales` [S] (the depth-anchored BA's; None: 1).
    Returns (K, E, median reprojection px after, tracks used, per-view depth scales [S]): the factor that puts each
    view's predicted depth onto the solved points (the median over the tracks anchored in it of solved / predicted
    depth; 1 where fewer than `min_anchors` are), the points' overall scale set from the depth."""
    import pycolmap

    S = E.shape[0]
    rec = pycolmap.Reconstruction()
    Kn, En = K.double().numpy(), E.double().numpy()
    for v in range(S):
        rec.add_camera_with_trivial_rig(_colmap_camera(Kn[v], w, h, v + 1))
    # every track at once: its point lifted from the query view's depth, and the views whose match reprojects
    # within max_error_px (the query view always)
    Xs, member_rows, pix_rows, anchors, zs = [], [], [], [], []
    k_in = torch.ones(S, dtype=F64) if scales is None else scales.to(F64)
    for i, q, obs in tracks:
        z = depth[i, q[:, 1].long(), q[:, 0].long()].to(F64)
        X = _lift(q.to(F64), z * k_in[i], K[i].to(F64), E[i].to(F64))
        members = torch.zeros(len(q), S, dtype=torch.bool)
        pix = torch.full((len(q), S, 2), float("nan"), dtype=F64)
        pix[:, i] = q.to(F64)
        members[:, i] = True
        for j, xy in obs:
            p, zc = _project(X, K[j].to(F64), E[j].to(F64))
            err = (p - xy.to(F64)).norm(dim=-1)
            ok = torch.isfinite(err) & (err < st.max_error_px) & (zc > 0)
            members[:, j] = ok
            pix[ok, j] = xy.to(F64)[ok]
        Xs.append(X), member_rows.append(members), pix_rows.append(pix)
        anchors.append(torch.full((len(q),), i)), zs.append(z)
    if not Xs:
        return K, E, float("nan"), 0, torch.ones(S, dtype=F64)
    members, pix = torch.cat(member_rows), torch.cat(pix_rows)
    keep = members.sum(1) >= 2
    X_all, members, pix = torch.cat(Xs)[keep], members[keep], pix[keep]
    anchor, z_all = torch.cat(anchors)[keep], torch.cat(zs)[keep]
    if not len(X_all):
        return K, E, float("nan"), 0, torch.ones(S, dtype=F64)
    if len(X_all) > st.max_ba_points:                                                  # a seeded subsample
        g = torch.Generator().manual_seed(st.seed)
        pick = torch.randperm(len(X_all), generator=g)[:st.max_ba_points].sort().values
        X_all, members, pix, anchor, z_all = X_all[pick], members[pick], pix[pick], anchor[pick], z_all[pick]
    # each view's keypoints are its observations in point order; a point's keypoint index in view v counts the
    # points before it that v observes
    kp_index = members.long().cumsum(0) - 1                                           # [P, S]
    for v in range(S):
        kp = pix[members[:, v], v].numpy().reshape(-1, 2) + 0.5
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{v}", keypoints=kp, camera_id=v + 1, image_id=v + 1),
                                         pycolmap.Rigid3d(En[v]))
    X_np, mem_np, idx_np = X_all.numpy(), members.numpy(), kp_index.numpy()
    views = np.arange(1, S + 1)
    colour = np.zeros(3, np.uint8)
    point_ids = []
    for n in range(len(X_np)):
        m = mem_np[n]
        track = pycolmap.Track([pycolmap.TrackElement(int(v), int(k)) for v, k in zip(views[m], idx_np[n, m])])
        point_ids.append(rec.add_point3D(X_np[n], track, colour))
    opt = pycolmap.BundleAdjustmentOptions()
    focal = st.refine_focal and st.points_focal
    opt.refine_focal_length = focal
    opt.refine_principal_point = False
    opt.refine_extra_params = False
    opt.print_summary = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opt.ceres.loss_function_scale = 1.0
    opt.ceres.solver_options.max_num_iterations = st.points_iterations
    opt.ceres.solver_options.num_threads = 1
    cfg = pycolmap.BundleAdjustmentConfig()
    for v in range(S):
        cfg.add_image(v + 1)
    # the first camera fixes 6 of the gauge's 7 degrees of freedom; the scale, left free (LM's damping keeps the
    # step finite), is set afterwards from the depth. (COLMAP's TWO_CAMS_FROM_WORLD gauge measured worse here:
    # AUC@30 7.6 against 19.6 on 4 arc scenes, and it lost the focal test.)
    cfg.set_constant_rig_from_world_pose(rec.image(1).frame_id)
    if not focal:
        for v in range(S):
            cfg.set_constant_cam_intrinsics(v + 1)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # Ceres' "linear solver failure" retries are its own business, not the user's
    try:
        adjuster = pycolmap.create_default_bundle_adjuster(opt, cfg, rec)
        adjuster.solve()
    finally:
        pycolmap.logging.minloglevel = level
    E2 = torch.stack([torch.as_tensor(rec.image(v + 1).cam_from_world().matrix(), dtype=F64) for v in range(S)])
    E4 = torch.eye(4, dtype=F64).repeat(S, 1, 1)
    E4[:, :3] = E2
    world_from_ref = torch.linalg.inv(E4[0])
    E2 = (E4 @ world_from_ref)[:, :3]
    K2 = K.clone().to(F64)
    for v in range(S):
        p = rec.camera(v + 1).params
        K2[v, 0, 0], K2[v, 1, 1] = float(p[0]), float(p[1])
    # back to the predicted depth's scale: the solved depth of each point in its query view against the predicted
    P = torch.as_tensor(np.stack([rec.points3D[pid].xyz for pid in point_ids]), dtype=F64)    # [P, 3] COLMAP world
    Pw = P @ E4[0, :3, :3].T + E4[0, :3, 3]                                            # into the first camera's frame
    zc = ((E2[anchor, :, :3] @ Pw[:, :, None])[..., 0] + E2[anchor, :, 3])[:, 2]
    good = zc > 0
    # the reference view's depth sets the scale, as in the depth-anchored BA (all the tracks where it has too few)
    ref = good & (anchor == 0)
    ratios = (z_all / zc)[ref if int(ref.sum()) >= min_anchors else good]
    s = float(np.median(ratios.numpy())) if len(ratios) else 1.0
    s = s if math.isfinite(s) and s > 0 else 1.0
    E2[:, :, 3] *= s
    # each view's depth onto the solved points: the predicted depth's scale differs between views (VGGT's depth is
    # one frame's only up to each view's scale: on the 36 validation scenes the tiny model's views are off one
    # another by 22 % (median |log|); the reprojection of a view's depth through the solved cameras needs it)
    k = torch.ones(S, dtype=F64)
    for v in range(S):
        sel = good & (anchor == v)
        if int(sel.sum()) >= min_anchors:
            kv = float(torch.median(zc[sel] * s / z_all[sel]))
            if math.isfinite(kv) and kv > 0:
                k[v] = kv
    if int(ref.sum()) >= min_anchors:
        k[0] = 1.0  # by the scale's definition (the median of the reciprocals is 1 only to rounding)
    rec.update_point_3d_errors()
    err = float(np.median([p.error for p in rec.points3D.values()])) if rec.num_points3D() else float("nan")
    return K2.float(), E2.float(), err, len(point_ids), k


def _skew_exp(w: Tensor) -> Tensor:
    """Rotation matrices [N, 3, 3] of axis-angle vectors w [N, 3] (Rodrigues; exact at 0, differentiable)."""
    theta = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = w / theta
    Kx = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    th = theta[..., None]
    small = th < 1e-8
    sin = torch.where(small, th, torch.sin(th))
    one_cos = torch.where(small, th * th / 2, 1 - torch.cos(th))
    eye = torch.eye(3, dtype=w.dtype).expand_as(Kx)
    return eye + sin * Kx + one_cos * (Kx @ Kx)


def _observations(matches: dict, depth: Tensor) -> dict:
    """Every kept match as one observation: anchor view a, its query pixel q and predicted depth there; observing
    view b, the matched pixel p and b's predicted depth there (0 where b has none)."""
    a, b, q, p, za, zb = [], [], [], [], [], []
    for (i, j), m in matches.items():
        ok = m.visible
        if not ok.any():
            continue
        qi, pj = m.xy_i[ok].to(F64), m.xy_j[ok].to(F64)
        a.append(torch.full((len(qi),), i))
        b.append(torch.full((len(qi),), j))
        q.append(qi)
        p.append(pj)
        za.append(depth[i, qi[:, 1].long(), qi[:, 0].long()].to(F64))
        zb.append(_bilinear(depth[j], pj.float()).to(F64))
    if not a:
        return {}
    return {"a": torch.cat(a), "b": torch.cat(b), "q": torch.cat(q), "p": torch.cat(p), "za": torch.cat(za),
            "zb": torch.cat(zb)}


class _DepthBA:
    """The depth-anchored bundle adjustment's model: per view a pose, a focal length and a depth scale; per
    observation (anchor a, query q, predicted depth za; observer b, matched pixel p, b's depth zb) the residuals
    [u - p_x, v - p_y, depth_weight * (log z_b - log(s_b zb))] of the anchor pixel lifted by s_a za and projected
    into b. `jacobian` is analytic, at the current state, for the increments (w, dt, dlog f, dlog s) of each view,
    applied as R <- exp(w) R, t <- t + dt, f <- f e^df, s <- s e^ds (`step`)."""

    def __init__(self, K: Tensor, E: Tensor, obs: dict, depth_weight: float, track: Tensor | None = None) -> None:
        self.a, self.b = obs["a"], obs["b"]
        # per-track log-depth offsets (free points along their anchor rays): track[k] is observation k's track
        self.track = track
        self.delta = torch.zeros(int(track.max()) + 1 if track is not None and len(track) else 0, dtype=F64)
        self.q, self.p, self.za, self.zb = obs["q"], obs["p"], obs["za"], obs["zb"]
        self.c = K[:, :2, 2].to(F64)
        self.f = K[:, 0, 0].to(F64).clone()
        self.aspect = (K[:, 1, 1] / K[:, 0, 0]).to(F64)
        self.R, self.t = E[:, :, :3].to(F64).clone(), E[:, :, 3].to(F64).clone()
        self.s = torch.ones(E.shape[0], dtype=F64)
        self.wd = depth_weight
        self.has_zb = self.zb > 0

    def _points(self):
        a, b = self.a, self.b
        z = self.za * self.s[a]
        if self.track is not None:
            z = z * self.delta[self.track].exp()
        fa = self.f[a]
        Xa = torch.stack([(self.q[:, 0] - self.c[a, 0]) / fa * z,
                          (self.q[:, 1] - self.c[a, 1]) / (fa * self.aspect[a]) * z, z], -1)
        d = Xa - self.t[a]
        Xw = (d[:, None, :] @ self.R[a])[:, 0]                              # R_a^T d
        RbXw = (self.R[b] @ Xw[..., None])[..., 0]
        Xb = RbXw + self.t[b]
        return Xa, d, Xw, RbXw, Xb

    def residuals(self, state: dict | None = None) -> Tensor:
        """[3, n] at the current state (or `state`, a candidate from `step`)."""
        keep = None
        if state is not None:
            keep = (self.R, self.t, self.f, self.s, self.delta)
            self.R, self.t, self.f, self.s = state["R"], state["t"], state["f"], state["s"]
            self.delta = state.get("delta", self.delta)
        try:
            *_, Xb = self._points()
            b = self.b
            z = Xb[:, 2].clamp_min(1e-9)
            u = self.f[b] * Xb[:, 0] / z + self.c[b, 0]
            v = self.f[b] * self.aspect[b] * Xb[:, 1] / z + self.c[b, 1]
            rd = torch.where(self.has_zb, torch.log(z) - torch.log((self.zb * self.s[b]).clamp_min(1e-12)),
                             torch.zeros_like(z))
            out = torch.stack([u - self.p[:, 0], v - self.p[:, 1], self.wd * rd])
            return torch.where(Xb[:, 2] > 1e-9, out, torch.full_like(out, 1e6))   # behind the camera: an outlier
        finally:
            if keep is not None:
                self.R, self.t, self.f, self.s, self.delta = keep

    def jacobian(self) -> Tensor:
        """[3, n, S * 8]: d residuals / d (w, dt, dlog f, dlog s) of every view, at zero increments."""
        a, b = self.a, self.b
        n, S = len(a), len(self.f)
        Xa, d, Xw, RbXw, Xb = self._points()
        x, y, z = Xb.unbind(-1)
        fb, asp = self.f[b], self.aspect[b]
        zero = torch.zeros_like(z)
        # d(u, v, log z) / d Xb: [n, 3, 3]
        P = torch.stack([torch.stack([fb / z, zero, -fb * x / z ** 2], -1),
                         torch.stack([zero, fb * asp / z, -fb * asp * y / z ** 2], -1),
                         torch.stack([zero, zero, self.wd / z], -1)], 1)
        P[:, 2] = torch.where(self.has_zb[:, None], P[:, 2], torch.zeros_like(P[:, 2]))

        def skew(v: Tensor) -> Tensor:
            o = torch.zeros(v.shape[0], 3, 3, dtype=v.dtype)
            o[:, 0, 1], o[:, 0, 2], o[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
            return o - o.transpose(1, 2)

        RbRaT = self.R[b] @ self.R[a].transpose(1, 2)
        dXb = {  # d Xb / d increment, [n, 3, k]
            "wb": -skew(RbXw), "tb": torch.eye(3, dtype=F64).expand(n, 3, 3),
            "wa": RbRaT @ skew(d), "ta": -RbRaT,
            "fa": (RbRaT @ torch.stack([-Xa[:, 0], -Xa[:, 1], zero], -1)[..., None]),
            "sa": (RbRaT @ Xa[..., None]),
        }
        # the observer's focal length scales its projection; its depth scale its predicted depth
        dfb = torch.stack([x / z * fb, y / z * fb * asp, zero], -1)
        dsb = torch.stack([zero, zero, torch.where(self.has_zb, -self.wd * torch.ones_like(z), zero)], -1)
        Ja = torch.cat([P @ dXb["wa"], P @ dXb["ta"], P @ dXb["fa"], P @ dXb["sa"]], -1)             # [n, 3, 8]
        Jb = torch.cat([P @ dXb["wb"], P @ dXb["tb"], dfb[..., None], dsb[..., None]], -1)
        eye = torch.eye(S, dtype=F64)
        J = eye[a][:, None, :, None] * Ja[:, :, None, :] + eye[b][:, None, :, None] * Jb[:, :, None, :]
        J = J.reshape(n, 3, S * 8)
        return J.permute(1, 0, 2)

    def track_columns(self, J: Tensor) -> Tensor:
        """[3, n]: d residuals / d (each observation's track log-depth offset), from `jacobian`'s J [3, n, S * 8]: the
        offset moves the point as the anchor view's depth scale does, for that observation alone."""
        n, S = len(self.a), len(self.f)
        return J.reshape(3, n, S, 8)[:, torch.arange(n), self.a, 7]

    def step(self, delta: Tensor, d_track: Tensor | None = None) -> dict:
        """The state after increments delta [S, 8] (and d_track [P] of the track offsets; not applied)."""
        out = {"R": _skew_exp(delta[:, :3]) @ self.R, "t": self.t + delta[:, 3:6], "f": self.f * delta[:, 6].exp(),
               "s": self.s * delta[:, 7].exp()}
        if d_track is not None:
            out["delta"] = self.delta + d_track
        return out


def _depth_bundle_adjust(K: Tensor, E: Tensor, obs: dict, st: SolverSettings, refine: Tensor,
                         free: Tensor | None = None, scales: list | None = None) -> tuple[Tensor, Tensor, float, int]:
    """Bundle adjustment anchored in the predicted depth: each observation's 3D point is its anchor pixel lifted by
    the anchor view's depth (times that view's depth scale, and with `ray_sigma` times its track's free factor
    e^delta, delta under the prior delta / ray_sigma), so the unknowns are the views' poses (the first fixed: the
    world), focal lengths (`refine_focal`) and depth scales (the first fixed at 1: the scale), and the tracks'
    offsets, eliminated per step on the Schur complement (each offset's block is a scalar). Residuals:
    the reprojection in the observing view (px, Huber at `ransac_px`, out beyond `max_error_px`) and, where the
    observing view has depth, `depth_weight` x the log ratio of the point's z there to its predicted depth (the depth
    says how far the point is, which pins the focal length against the distance: a free-point BA can trade one for
    the other). Levenberg-Marquardt on the analytic Jacobian (8 numbers a view: one small dense system).
    `refine`: [S] bool, the views whose pose may move. Returns (K, E, median reprojection px of the inliers,
    inliers)."""
    S = E.shape[0]
    if len(obs["a"]) > st.max_observations:  # a seeded subsample: the cost is linear in it, the accuracy saturates
        pick = torch.randperm(len(obs["a"]), generator=torch.Generator().manual_seed(st.seed))[:st.max_observations]
        obs = {k: v[pick] for k, v in obs.items()}
    track = None
    if st.ray_sigma > 0:  # one track per anchor pixel: its depth free along the anchor ray, under a prior
        key = (obs["a"] * 1_000_003 + obs["q"][:, 1].round().long()) * 1_000_003 + obs["q"][:, 0].round().long()
        track = torch.unique(key, return_inverse=True)[1]
    ba = _DepthBA(K, E, obs, st.depth_weight, track)
    if free is None:
        free = torch.ones(S, 8, dtype=torch.bool)
        free[0, :6] = False          # the world
        free[0, 7] = False           # the scale
        free[~refine, :6] = False
        if not st.refine_focal:
            free[:, 6] = False
    mask = free.reshape(-1)
    n = len(obs["a"])

    def weights(r: Tensor) -> Tensor:
        e = torch.sqrt(r[0] ** 2 + r[1] ** 2)
        w = torch.where(e <= st.ransac_px, torch.ones_like(e), st.ransac_px / e.clamp_min(1e-12))   # Huber
        return torch.where(e > st.max_error_px, torch.zeros_like(w), w)                             # outliers out

    lam, prev = 1e-3, float("inf")
    r = ba.residuals()
    f_init = ba.f.clone()
    # a prior on each focal length: log(f / f_init) / focal_sigma, weighted as `focal_prior_obs` observations of
    # one px (small arcs constrain a focal length weakly; outliers then walk it away)
    per_view = torch.bincount(torch.cat([obs["a"], obs["b"]]), minlength=S).to(F64)
    prior_w = torch.full((S,), float(st.focal_prior_obs), dtype=F64) * (per_view > 0)
    track, P = ba.track, len(ba.delta)

    def prior(f: Tensor) -> Tensor:
        return torch.log(f / f_init) / st.focal_sigma

    def cost(rc: Tensor, fc: Tensor, dc: Tensor, ww: Tensor) -> float:
        c = float((ww * torch.cat([rc.reshape(-1), prior(fc)]) ** 2).sum())
        return c + (float(((dc / st.ray_sigma) ** 2).sum()) if P else 0.0)

    for _ in range(st.ba_iterations):
        w = weights(r)
        Jfull = ba.jacobian()                                                 # [3, n, S * 8]
        J = Jfull.reshape(3 * n, S * 8)
        Jp = torch.zeros(S, S * 8, dtype=F64)
        Jp[torch.arange(S), torch.arange(S) * 8 + 6] = 1.0 / st.focal_sigma
        J = torch.cat([J, Jp])[:, mask]
        ww = torch.cat([w.repeat(3), prior_w])
        rr = torch.cat([r.reshape(-1), prior(ba.f)])
        JW = J * ww[:, None]
        H, g = JW.T @ J, JW.T @ rr
        base = cost(r, ba.f, ba.delta, ww)
        if P:
            # the track offsets: each one's column is its anchor view's depth-scale column, for its observations;
            # the camera block is solved on the Schur complement of the (diagonal) track block
            jt = ba.track_columns(Jfull)                                      # [3, n]
            wt = w[None] * jt                                                 # [3, n]
            Htt = torch.zeros(P, dtype=F64).index_add_(0, track, (wt * jt).sum(0)) + 1.0 / st.ray_sigma ** 2
            gt = torch.zeros(P, dtype=F64).index_add_(0, track, (wt * r).sum(0)) + ba.delta / st.ray_sigma ** 2
            Jc = J[:3 * n].reshape(3, n, -1)                                  # [3, n, m]
            Hct = torch.zeros(P, Jc.shape[-1], dtype=F64).index_add_(0, track, (wt[..., None] * Jc).sum(0))  # [P, m]
        improved = False
        if _ and base > 0 and (prev - base) < 1e-6 * base:   # converged
            break
        prev = base
        for _try in range(8):
            delta = torch.zeros(S * 8, dtype=F64)
            A = H + lam * torch.diag(H.diagonal().clamp_min(1e-9))
            d_track = None
            if P:
                Dt = Htt * (1 + lam)
                A = A - Hct.T @ (Hct / Dt[:, None])
                dc = torch.linalg.solve(A, -(g - Hct.T @ (gt / Dt)))
                d_track = -(gt + Hct @ dc) / Dt
            else:
                dc = torch.linalg.solve(A, -g)
            delta[mask] = dc
            cand = ba.step(delta.reshape(S, 8), d_track)
            rc = ba.residuals(cand)
            if torch.isfinite(rc).all() and cost(rc, cand["f"], cand.get("delta", ba.delta), ww) < base:
                ba.R, ba.t, ba.f, ba.s = cand["R"], cand["t"], cand["f"], cand["s"]
                ba.delta = cand.get("delta", ba.delta)
                r = rc
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 5
        if not improved or float(delta.abs().max()) < 1e-8:
            break
    if scales is not None:
        scales[:] = ba.s.tolist()
    E2 = torch.cat([ba.R, ba.t[..., None]], -1)
    K2 = K.to(F64).clone()
    K2[:, 0, 0] = ba.f
    K2[:, 1, 1] = ba.f * ba.aspect
    e = torch.sqrt(r[0] ** 2 + r[1] ** 2)
    inl = e <= st.max_error_px
    return K2, E2, float(e[inl].median()) if inl.any() else float("nan"), int(inl.sum())


def _median_reprojection(K: Tensor, E: Tensor, depth: Tensor, tracks) -> float:
    errs = []
    for i, q, obs in tracks:
        z = depth[i, q[:, 1].long(), q[:, 0].long()].to(F64)
        X = _lift(q.to(F64), z, K[i].to(F64), E[i].to(F64))
        for j, xy in obs:
            p, _ = _project(X, K[j].to(F64), E[j].to(F64))
            e = (p - xy.to(F64)).norm(dim=-1)
            errs.append(e[torch.isfinite(e)])
    e = torch.cat(errs) if errs else torch.zeros(0)
    return float(e.median()) if e.numel() else float("nan")


def solve_cameras(descriptors: Tensor, depth: Tensor, K: Tensor, head_cam_from_world: Tensor, temperature: float,
                  settings: SolverSettings | None = None, images: Tensor | None = None) -> SolvedCameras:
    """Solve the cameras of S views from their match descriptors [S, D, H, W], predicted z-depth [S, H, W] (0 = none),
    intrinsics K [S, 3, 3] (predicted or given, pixels of these images) and the camera head's cam_from_world
    [S, 3, 4] (initialisation and fallback), with the match head's `temperature`; `images` [S, 3, H, W] in [0, 1]
    only for `settings.render_refine`. See the module docstring."""
    st = settings or SolverSettings()
    if st.render_refine and (images is None or tuple(images.shape[-2:]) != tuple(descriptors.shape[-2:])):
        raise SolverError("render_refine: pass the images [S, 3, H, W] the descriptors were computed from")
    if descriptors.dim() != 4 or depth.dim() != 3:
        raise SolverError(f"descriptors [S, D, H, W] and depth [S, H, W] expected, got {list(descriptors.shape)} "
                          f"and {list(depth.shape)}")
    S, _, h, w = descriptors.shape
    if depth.shape != (S, h, w) or K.shape != (S, 3, 3) or head_cam_from_world.shape != (S, 3, 4):
        raise SolverError(f"depth {list(depth.shape)}, K {list(K.shape)} and cameras {list(head_cam_from_world.shape)}"
                          f" must describe the {S} views of {w}x{h} the descriptors do")
    if S < 2:
        raise SolverError("the camera solver needs at least 2 views; one view has no relative pose to solve")
    depth = torch.nan_to_num(depth.detach().float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0)
    K = K.detach().to(F64).cpu()
    E_head = head_cam_from_world.detach().to(F64).cpu()
    if not torch.isfinite(E_head).all():
        E_head = torch.eye(3, 4, dtype=F64).repeat(S, 1, 1)
    # the reference view is the world: the head's poses relative to it
    E4 = torch.eye(4, dtype=F64).repeat(S, 1, 1)
    E4[:, :3] = E_head
    E_head = (E4 @ torch.linalg.inv(E4[0]))[:, :3]
    stages = [Stage("head", 0.0, S)]
    t = time.perf_counter()
    matches = match_views(descriptors.detach().float().cpu(), depth.cpu(), temperature, st)
    stages.append(Stage("match", time.perf_counter() - t, 0))
    t = time.perf_counter()
    posed: dict[int, Tensor] = {0: torch.eye(3, 4, dtype=F64)}
    source, inliers = ["reference"] + ["head"] * (S - 1), [0] * S
    todo = set(range(1, S))
    while todo:
        count = {j: sum(int(matches[p].visible.sum()) for k in posed for p in ((k, j), (j, k)) if p in matches)
                 for j in todo}
        j = max(todo, key=lambda v: (count[v], -v))
        todo.remove(j)
        xy, X = _correspondences_2d3d(j, posed, matches, depth, K)
        r = _pnp(xy.numpy(), X.numpy(), K[j].numpy(), w, h, st, st.seed + j) if len(xy) >= st.min_inliers else None
        if r is not None and r[1] >= st.min_inliers and np.isfinite(r[0]).all():
            posed[j] = torch.as_tensor(r[0], dtype=F64)
            source[j], inliers[j] = "pnp", r[1]
    E = torch.stack([posed.get(v, E_head[v]) for v in range(S)])
    E_pnp = E.clone()
    stages.append(Stage("pnp", time.perf_counter() - t, len(posed)))
    tracks = _tracks(matches, depth.cpu(), S)
    reproj = _median_reprojection(K, E, depth, tracks)
    n_tracks = 0
    scales = None
    rounds = st.guided if st.bundle_adjust and len(posed) >= 2 else ()
    for r_i, window in enumerate(rounds or ((None,) if st.bundle_adjust and len(posed) >= 2 else ())):
        t = time.perf_counter()
        if window is not None:
            matches = guided_matches(descriptors.detach().float().cpu(), depth.cpu(), K, E, temperature, window, st,
                                     set(posed))
            tracks = _tracks(matches, depth.cpu(), S)
            stages.append(Stage(f"guided {window} px", time.perf_counter() - t, 0))
            t = time.perf_counter()
        found: list = []
        Kb, Eb = K, E
        if st.bundle in ("depth", "depth+points"):
            obs = _observations(matches, depth)
            refine = torch.tensor([v in posed for v in range(S)])
            Kb, Eb, err, n_tracks = (_depth_bundle_adjust(K, E, obs, st, refine, scales=found) if obs else
                                     (K, E, float("nan"), 0))
        if st.bundle in ("points", "depth+points"):
            lift = torch.tensor(found, dtype=F64) if found else None
            Kb, Eb, err, n_tracks, k_points = _bundle_adjust(Kb.to(F64), Eb.to(F64), depth, tracks, w, h, st, lift)
            found = k_points.tolist()
        ok = math.isfinite(err) and torch.isfinite(Eb).all() and torch.isfinite(Kb).all() and (Kb[:, 0, 0] > 0).all()
        if ok:
            K, E, reproj = Kb.to(F64), Eb.to(F64), err
            if found:
                scales = torch.tensor(found, dtype=F64)
            for v in posed:
                if v:
                    source[v] = "ba"
            # a fallback view stays the head's (BA refined it from tracks it may not have: keep what BA gave only
            # for views PnP had posed)
            E = torch.stack([E[v] if source[v] != "head" else E_head[v] for v in range(S)])
        stages.append(Stage("ba", time.perf_counter() - t, len(posed) if ok else 0))
        if not ok:
            break
    if st.render_refine and sum(v in ("pnp", "ba") for v in source):
        from .pose_refine import refine_poses

        t = time.perf_counter()
        sc = torch.ones(S, dtype=F64) if scales is None else scales
        rr = refine_poses(images, depth * sc[:, None, None].float(), K, E,
                          [v for v in range(S) if source[v] in ("pnp", "ba")])
        E = rr.cam_from_world
        for v in range(S):
            if rr.moved[v]:
                source[v] = "render"
        stages.append(Stage("render refine", time.perf_counter() - t, sum(rr.moved)))
    warnings = []
    fallback = [v for v in range(S) if source[v] == "head"]
    if scales is not None:  # a view that fell back keeps its depth as predicted
        scales = torch.where(torch.tensor([source[v] == "head" for v in range(S)]), torch.ones_like(scales), scales)
    if fallback:
        warnings.append(f"the solver could not pose view(s) {', '.join(map(str, fallback))} from the matches (fewer "
                        f"than {st.min_inliers} PnP inliers): they keep the camera head's pose, which may be wrong")
    if math.isfinite(reproj) and reproj > 2 * st.ransac_px:
        warnings.append(f"the solved cameras reproject the tracks with a median error of {reproj:.1f} px: the matches "
                        "or the depth disagree between views")
    return SolvedCameras(K.float(), E.float(), source, inliers, reproj, stages, warnings, n_tracks,
                         pnp_cam_from_world=E_pnp.float(),
                         depth_scales=(torch.ones(S) if scales is None else scales.float()))


def trust_warnings(sol: SolvedCameras, *, min_share: float = 0.25, max_disagreement_deg: float = 20.0) -> list[str]:
    """Why the solved cameras may not be trusted, one sentence each: the solver's own (views it could not pose, a
    large reprojection error), views posed on few inliers (under `min_share` of the view's matches), and a
    camera head that disagrees with the solver by more than `max_disagreement_deg` (median rotation): one of the
    two is wrong."""
    out = list(sol.warnings)
    weak = [v for v, (src, k) in enumerate(zip(sol.source, sol.inliers)) if src in ("pnp", "ba", "render") and 0 < k < 60]
    if weak:
        out.append(f"view(s) {', '.join(map(str, weak))} were posed on fewer than 60 matching points: their cameras "
                   "rest on little evidence")
    rot, trans = sol.head_disagreement_deg, sol.head_translation_disagreement_deg
    if (math.isfinite(rot) and rot > max_disagreement_deg) or (math.isfinite(trans) and trans > 1.5 * max_disagreement_deg):
        out.append(f"the camera head and the solver disagree (median rotation {rot:.0f} deg, translation direction "
                   f"{trans:.0f} deg between pairs): one of them is wrong; the solved cameras are used, check that the "
                   "views overlap and are of one scene, or give --cameras / --intrinsics")
    return out


# ----------------------------------------------------------------------------- geometry with solved cameras

def depth_scale_for(depth: Tensor, cameras) -> float:
    """The one factor s that puts VGGT's up-to-scale depth [S, H, W] (0 = none) into known `cameras`
    (renderers.Camera) in VGGT's canonical frame (the first camera the world, the valid points at a mean distance of
    1 from it, as GeometrySource.oracle normalises): the s at which the depth's points, lifted by the cameras, have
    that mean distance (bisection in log s; the mean distance grows with s). Measured against criteria that look
    for agreement between views: depth agreement is biased to large s (the baseline vanishes against the depth),
    colour agreement missed the true scale by 3-4x on the demo's 90-degree-apart views; VGGT's depth itself is
    trained to this normalisation (true / predicted median 0.84-0.97 on the demo scene)."""
    from .geometry import unproject

    valid = depth > 0
    if not valid.any():
        return 1.0

    def mean_dist(s: float) -> float:
        return float(unproject(depth.double() * s, cameras)[valid].norm(dim=-1).mean())

    lo, hi = math.log(1e-3), math.log(1e3)
    for _ in range(40):
        mid = (lo + hi) / 2
        if mean_dist(math.exp(mid)) < 1.0:
            lo = mid
        else:
            hi = mid
    return math.exp((lo + hi) / 2)


def fit_depth_to_cameras(descriptors: Tensor, depth: Tensor, cameras, temperature: float,
                         settings: SolverSettings | None = None) -> Tensor:
    """Per-view factors [S] that put VGGT's up-to-scale depth [S, H, W] into known `cameras` (renderers.Camera):
    the depth first scaled by depth_scale_for (VGGT's normalisation), then the match head's correspondences
    (guided by the cameras and that depth, window `settings.guided[0]` px) and the depth-anchored bundle
    adjustment with the poses and focal lengths held and only the views' depth scales free: the scales under
    which the matched pixels land where the cameras say. Falls back to the one normalisation factor where too
    few matches remain."""
    st = settings or SolverSettings()
    S = depth.shape[0]
    k0 = depth_scale_for(depth, cameras)
    if S < 2:
        return torch.full((S,), k0)
    K, E = cameras.K.detach().to(F64), cameras.cam_from_world.detach().to(F64)
    d0 = depth.float() * k0
    window = st.guided[0] if st.guided else 6
    matches = guided_matches(descriptors.detach().float().cpu(), d0.cpu(), K, E, temperature, window, st,
                             set(range(S)))
    obs = _observations(matches, d0.cpu())
    if not obs or len(obs["a"]) < st.min_inliers:
        return torch.full((S,), k0)
    free = torch.zeros(S, 8, dtype=torch.bool)
    free[:, 7] = True
    scales: list = []
    # the views' scales alone: free track depths would take up what the scales are to say
    _depth_bundle_adjust(K, E, obs, replace(st, ray_sigma=0.0), torch.zeros(S, dtype=torch.bool), free=free,
                         scales=scales)
    out = torch.tensor(scales, dtype=torch.float32) * k0
    return torch.where(torch.isfinite(out) & (out > 0), out, torch.full_like(out, k0))


def given_intrinsics_settings(settings: SolverSettings | None = None) -> SolverSettings:
    """The solver's settings for intrinsics the user gave (`--intrinsics`, eval-geometry's `--intrinsics true`):
    the focal lengths held, not refined. Measured on the 36 validation scenes with the true K (AUC@30 m30 / m90 /
    varied / mean): held 98.9 / 94.5 / 55.7 / 83.0, refined under the 20 % prior 87.8 / 87.0 / 54.4 / 76.4 (the
    bundle adjustment walks a right focal length off by 2-4 %)."""
    return replace(settings or SolverSettings(), refine_focal=False)


CAMERA_SOURCES = ("solved", "head")  # what the geometry built from VGGT outputs carries: the solver's or the head's


def solve_geometry(model, matcher, src, *, K=None, settings: SolverSettings | None = None):
    """A GeometrySource from VGGT outputs (`src`, `GeometrySource.from_vggt`) given the solved cameras: the match
    head's descriptors of src.images, the predicted depth, the intrinsics `K` [S, 3, 3] (pixels of src's images;
    None: the head's; given, they are held: given_intrinsics_settings) and the head's poses as initialisation.
    Returns (source, SolvedCameras). Views the solver
    could not pose keep the head's pose (SolvedCameras.source says which); with fewer than 2 views the head's
    cameras are returned unchanged with a SolvedCameras of the head alone."""
    from renderers import Camera

    from .correspondence import describe
    from .geometry import GeometrySource, unproject

    S = len(src)
    Kin = (src.cameras.K if K is None else torch.as_tensor(K)).detach().float().cpu()
    if K is not None:  # given intrinsics are held
        settings = given_intrinsics_settings(settings)
    if S < 2:
        sol = SolvedCameras(Kin, src.cameras.cam_from_world.detach().float().cpu(), ["reference"], [0], float("nan"),
                            [Stage("head", 0.0, 1)], ["one view: nothing to solve, the head's camera is used"])
        return src, sol
    images = src.images.permute(0, 3, 1, 2).contiguous()
    t = time.perf_counter()
    desc = describe(model, matcher, images)
    t_desc = time.perf_counter() - t
    sol = solve_cameras(desc, src.depth, Kin, src.cameras.cam_from_world, float(matcher.temperature.detach()),
                        settings, images=images)
    sol.stages.insert(1, Stage("descriptors", t_desc, 0))
    flat = [v for v in range(S) if float(images[v].std()) < 0.01]
    if flat:  # all-black (or uniform) frames: the descriptors still match (by position), but say nothing of the scene
        sol.warnings.append(f"frame(s) {', '.join(map(str, flat))} carry no texture (pixel spread under 1 %): the "
                            "matches and so the solved cameras there mean nothing")
    cams = Camera(sol.K, sol.cam_from_world, src.cameras.width, src.cameras.height)
    # each view's depth at the solved scale (SolvedCameras.depth_scales; the reference view's stays as predicted)
    depth = src.depth * sol.depth_scales.to(src.depth)[:, None, None]
    out = GeometrySource(src.images, cams, depth, src.confidence, unproject(depth, cams), torch.eye(4), src.kind)
    # the head against the solver: a large disagreement means one of them is wrong (the trust warning says so)
    from .geometry import rotation_angle_deg
    solved = [v for v in range(S) if sol.source[v] not in ("head", "reference")]
    if solved:
        E_head = src.cameras.cam_from_world.detach().double()
        ang = rotation_angle_deg(E_head[solved, :, :3] @ E_head[0, :, :3].T, sol.cam_from_world[solved, :, :3].double())
        sol.head_disagreement_deg = float(ang.median())
        from .pose_errors import relative_pose_errors
        _, trans = relative_pose_errors(E_head, sol.cam_from_world.double())
        sol.head_translation_disagreement_deg = float(trans.median())
    return out, sol
