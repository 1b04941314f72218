"""Geometry evaluation as the field measures it: cameras (RRA / RTA / AUC), depth (AbsRel, δ<1.25) and points
(accuracy, completeness, Chamfer after a similarity alignment), on every scene of a dataset with cameras.

Conventions (docs/conventions.md): cameras are OpenCV `cam_from_world` [R | t] 3x4, depth is z
along the optical axis, the world is the first camera at VGGT's scale (what `distill.data.make_sample` gives).

Cameras, following VGGT's release protocol (evaluation/test_co3d.py, re-implemented here):
- every pair i < j of the N frames gives the relative pose cam_i_from_cam_j = E_i E_j^-1, i.e.
  R_ij = R_i R_j^T and t_ij = t_i - R_ij t_j (predicted and true alike);
- rotation error: the geodesic angle of R_ij_pred^T R_ij_true, in degrees [0, 180]; it is the same for the
  reverse pair (cam_j_from_cam_i), so the pair direction matters only for the translation;
- translation error: the angle between the unit vectors of t_ij_pred and t_ij_true (scale-free), folded as the
  release does, min(a, 180 - a), so a flipped direction counts as right and the error lies in [0, 90]; two
  zero-length translations (coinciding camera centres) give 0, one zero-length translation gives 90;
- RRA@τ / RTA@τ: percent of pairs whose rotation / translation error is < τ degrees;
- AUC@τ: percent, the release's discrete area: the mean over the integer thresholds k = 1..τ of the fraction of
  pairs whose max(rotation error, translation error) is < k (the last threshold inclusive, as np.histogram's
  last bin, so an error of exactly τ counts there). Non-finite errors never count.
Depth: AbsRel = mean |s p - t| / t and δ1 = percent of pixels with max(s p / t, t / s p) < 1.25 over the
valid pixels (true > 0, predicted finite and > 0, and the given mask), with s = median(t) / median(p) per frame
("frame") or over all valid pixels of the scene ("scene"); medians average the two middle values; both
statistics are means over all valid pixels of the scene (pixel-weighted), so the two columns differ only in
the scaling.
Points: the predicted world points are aligned to the true ones by the least-squares similarity (Umeyama) on
corresponding valid pixels; then, on one seeded subsample of those pixels (the same rows of both clouds):
accuracy = mean distance from each aligned predicted point to its nearest true point, completeness = mean
distance from each true point to its nearest aligned predicted point, Chamfer = their mean; in the truth's
units and divided by the scene's extent (the mean distance of the valid true points to their centroid: *_rel).
Intrinsics: FoV err = the mean |predicted - true| horizontal field of view 2 atan(W / 2 fx) in degrees over the
views (a method's views with a finite K; identity has none).
Methods: the model, "colmap" when asked (`GeometrySettings.colmap`: COLMAP's SIFT, matching and incremental
mapping on the same views, `distill.sfm`; cameras only, and a view it does not register fails every pair it is
in), "identity" (every camera at the first camera's pose, a constant depth equal to the median
true depth, points = that depth unprojected by the true K from the first camera: what knowing nothing gives)
and "oracle" (the truth itself: AUC 100, AbsRel 0, Chamfer 0; the sanity row).
Aggregation: the "mean" rows pool the pairs of all scenes for the camera metrics (as the release pools a
category's sequences) and average the per-scene values for the FoV, depth and points.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .errors import DistillError
from .pose_errors import relative_pose_errors  # noqa: F401  (public here too: the camera metrics' entry)

# "model": the model's cameras as the geometry carries them (solved by distill.camera_solver when a match head is
# given, else the camera head's); with the solver also its stages: "model · pnp" (before bundle adjustment) and
# "model · head" (the camera head alone)
METHODS = ("model", "model · pnp", "model · head", "colmap", "identity", "oracle")
SOLVER_ROWS = {"model · head": "head", "model · pnp": "pnp", "model": "ba"}
THRESHOLDS = (5, 15, 30)
CAMERA_KEYS = tuple(f"{m}{t}" for m in ("rra", "rta", "auc") for t in THRESHOLDS)
INTRINSIC_KEYS = ("fov_err",)
DEPTH_KEYS = ("absrel_frame", "delta1_frame", "absrel_scene", "delta1_scene")
POINT_KEYS = ("acc", "comp", "chamfer", "acc_rel", "comp_rel", "chamfer_rel")
# the table's columns: key -> (header, format)
COLUMNS = {"rra15": ("RRA@15", "{:.1f}"), "rta15": ("RTA@15", "{:.1f}"), "auc5": ("AUC@5", "{:.1f}"),
           "auc15": ("AUC@15", "{:.1f}"), "auc30": ("AUC@30", "{:.1f}"), "fov_err": ("FoV err (°)", "{:.1f}"),
           "absrel_frame": ("AbsRel (frame median)", "{:.3f}"), "delta1_frame": ("δ1 (frame)", "{:.1f}"),
           "absrel_scene": ("AbsRel (scene scale)", "{:.3f}"), "delta1_scene": ("δ1 (scene)", "{:.1f}"),
           "acc": ("Acc", "{:.4f}"), "comp": ("Comp", "{:.4f}"), "chamfer": ("Chamfer", "{:.4f}")}
F64 = torch.float64


def _check(name: str, x: Tensor, shape: tuple) -> None:
    """shape: ints or None (any size) for every dim."""
    if not isinstance(x, Tensor) or x.dim() != len(shape) or any(
            s is not None and d != s for d, s in zip(x.shape, shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        got = list(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise DistillError(f"{name}: expected a tensor of shape {want}, got {got}")


# ------------------------------------------------------------------------------------------------- cameras
def pose_auc(rot_err_deg: Tensor, trans_err_deg: Tensor, max_threshold: int) -> float:
    """AUC@max_threshold in percent (0..100), VGGT's discrete definition: the mean over k = 1..max_threshold of
    the fraction of pairs with max(rot, trans) error < k (<= for the last k). Non-finite errors never count."""
    if int(max_threshold) != max_threshold or max_threshold < 1:
        raise DistillError(f"max_threshold: expected a positive integer number of degrees, got {max_threshold}")
    err = torch.maximum(rot_err_deg.to(F64), trans_err_deg.to(F64))
    if err.numel() == 0:
        return float("nan")
    err = torch.where(torch.isfinite(err), err, torch.full_like(err, math.inf))
    k = torch.arange(1, int(max_threshold) + 1, dtype=F64)
    below = err[None, :] < k[:, None]
    below[-1] = err <= k[-1]
    return float(below.double().mean(1).mean()) * 100.0


def pose_metrics(rot_err_deg: Tensor, trans_err_deg: Tensor, thresholds=THRESHOLDS) -> dict:
    """RRA@τ, RTA@τ (percent of pairs with error < τ) and AUC@τ (percent, see pose_auc) for each τ:
    keys rra5, rta5, auc5, ... (float)."""
    out = {}
    n = max(rot_err_deg.numel(), 1)
    for t in thresholds:
        out[f"rra{t}"] = float((rot_err_deg < t).sum()) / n * 100.0 if rot_err_deg.numel() else float("nan")
        out[f"rta{t}"] = float((trans_err_deg < t).sum()) / n * 100.0 if trans_err_deg.numel() else float("nan")
        out[f"auc{t}"] = pose_auc(rot_err_deg, trans_err_deg, t)
    return out


# ------------------------------------------------------------------------------------------------- depth
def _median(x: Tensor) -> Tensor:
    """Median of a 1-D tensor, the mean of the two middle values for an even count."""
    s = x.sort().values
    n = s.numel()
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def depth_metrics(pred: Tensor, true: Tensor, valid: Tensor | None = None) -> dict:
    """AbsRel and δ<1.25 of z-depths after median scaling, per frame and per scene.

    pred, true: [S, H, W] z-depth (any consistent units; true 0 = no hit); valid: [S, H, W] bool or None (all).
    Pixels count where valid, true > 0 and pred is finite and > 0. Scales: s_f = median(t_f) / median(p_f) for
    each frame f ("frame"), one s = median(t) / median(p) over all valid pixels ("scene"). Returns
    absrel_frame, delta1_frame, absrel_scene, delta1_scene (AbsRel as a fraction, δ1 in percent; means over
    all valid pixels of the scene; NaN without valid pixels) and pixels (the count)."""
    _check("pred depth", pred, (None, None, None))
    _check("true depth", true, tuple(pred.shape))
    p, t = pred.detach().to("cpu", F64), true.detach().to("cpu", F64)
    m = torch.isfinite(p) & (p > 0) & torch.isfinite(t) & (t > 0)
    if valid is not None:
        _check("valid", valid, tuple(pred.shape))
        m &= valid.detach().to("cpu", torch.bool)
    out = {"pixels": int(m.sum())}
    if not m.any():
        return out | {k: float("nan") for k in DEPTH_KEYS}

    def stats(sp: Tensor, tv: Tensor) -> tuple[float, float]:
        ratio = torch.maximum(sp / tv, tv / sp)
        return float(((sp - tv).abs() / tv).mean()), float((ratio < 1.25).double().mean()) * 100.0

    frames_p, frames_t = [], []
    for f in range(p.shape[0]):
        pf, tf = p[f][m[f]], t[f][m[f]]
        if pf.numel():
            frames_p.append(pf * (_median(tf) / _median(pf)))
            frames_t.append(tf)
    out["absrel_frame"], out["delta1_frame"] = stats(torch.cat(frames_p), torch.cat(frames_t))
    pv, tv = p[m], t[m]
    out["absrel_scene"], out["delta1_scene"] = stats(pv * (_median(tv) / _median(pv)), tv)
    return out


# ------------------------------------------------------------------------------------------------- points
def umeyama(src: Tensor, dst: Tensor, with_scale: bool = True) -> tuple[float, Tensor, Tensor]:
    """Least-squares similarity dst ≈ s R src + t (Umeyama 1991), reflection-safe (det R = +1).

    src, dst: [N, 3] corresponding points. Returns (s, R [3, 3], t [3]) in float64; s = 1 without with_scale;
    a degenerate src (all points equal) gives s = 0 (every point maps onto dst's centroid)."""
    _check("src", src, (None, 3))
    _check("dst", dst, (src.shape[0], 3))
    if src.shape[0] < 1:
        raise DistillError("umeyama: needs at least one pair of points, got none")
    x, y = src.detach().to("cpu", F64), dst.detach().to("cpu", F64)
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / x.shape[0]                      # [3, 3], Σ_xy of the paper
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.ones(3, dtype=F64)
    if torch.det(U) * torch.det(Vh) < 0:
        d[2] = -1.0
    R = U @ torch.diag(d) @ Vh
    var = float((xc ** 2).sum(1).mean())
    s = float((S * d).sum()) / var if with_scale and var > 0 else (0.0 if with_scale else 1.0)
    return s, R, my - s * R @ mx


def _nearest_distances(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """(for each row of a the distance to its nearest row of b, and the same for b to a), exact, float64: a k-d
    tree (scipy's cKDTree) answers in milliseconds where a dense distance matrix of 20k x 20k takes seconds."""
    from scipy.spatial import cKDTree

    a_np, b_np = a.numpy(), b.numpy()
    a_to_b, _ = cKDTree(b_np).query(a_np, k=1)
    b_to_a, _ = cKDTree(a_np).query(b_np, k=1)
    return torch.from_numpy(a_to_b), torch.from_numpy(b_to_a)


def point_metrics(pred: Tensor, true: Tensor, *, max_points: int = 20000, seed: int = 0, align: bool = True,
                  with_scale: bool = True) -> dict:
    """Accuracy, completeness and Chamfer distance of a predicted point cloud against the true one.

    pred, true: [N, 3] world points of the same N pixels (paired rows; rows with a non-finite coordinate are
    dropped). With `align` the prediction is first mapped onto the truth by `umeyama` on all pairs (with_scale:
    a similarity, else rigid). Then one seeded subsample of at most `max_points` rows (the same rows of both)
    gives acc = mean over aligned predicted points of the distance to the nearest true point, comp = mean over
    true points of the distance to the nearest aligned predicted point, chamfer = (acc + comp) / 2, in the
    truth's units; acc_rel, comp_rel, chamfer_rel divide them by extent = the mean distance of the true points
    to their centroid. Also returns points (the subsample's size), scale (Umeyama's s). NaN without points."""
    _check("pred points", pred, (None, 3))
    _check("true points", true, (pred.shape[0], 3))
    if max_points < 1:
        raise DistillError(f"max_points: expected a positive number, got {max_points}")
    p, t = pred.detach().to("cpu", F64), true.detach().to("cpu", F64)
    keep = torch.isfinite(p).all(1) & torch.isfinite(t).all(1)
    p, t = p[keep], t[keep]
    if p.shape[0] == 0:
        return {k: float("nan") for k in POINT_KEYS} | {"points": 0, "scale": float("nan"), "extent": float("nan")}
    s = 1.0
    if align:
        s, R, tr = umeyama(p, t, with_scale)
        p = s * p @ R.T + tr
    extent = float((t - t.mean(0)).norm(dim=1).mean())
    if p.shape[0] > max_points:
        g = torch.Generator().manual_seed(int(seed))
        rows = torch.randperm(p.shape[0], generator=g)[:max_points]
        p, t = p[rows], t[rows]
    acc_d, comp_d = _nearest_distances(p, t)
    acc, comp = float(acc_d.mean()), float(comp_d.mean())
    rel = extent if extent > 0 else math.nan
    return {"acc": acc, "comp": comp, "chamfer": (acc + comp) / 2, "acc_rel": acc / rel, "comp_rel": comp / rel,
            "chamfer_rel": (acc + comp) / 2 / rel, "points": int(p.shape[0]), "scale": s, "extent": extent}


# ------------------------------------------------------------------------------------------------- the table
@dataclass
class GeometrySettings:
    views: int = 8              # the first `views` views of each scene (all when a scene has fewer)
    max_scenes: int = 0         # 0: every scene
    seed: int = 0               # the point subsample's seed (scene k uses seed + k)
    max_points: int = 20000     # points per cloud for accuracy / completeness
    patch_size: int = 14        # crop to multiples of this without a model (a model gives its own)
    allow_outside: bool = False  # read files a transforms.json names outside its scene folder
    colmap: bool = False        # add COLMAP's cameras as a baseline row (distill.sfm; seconds a scene)
    cameras: str = "solved"     # the model's cameras: "solved" (needs a match head; else the head's) or "head"
    intrinsics: str = "model"   # what the solver starts from: the head's K ("model") or the dataset's ("true",
    #                             held: camera_solver.given_intrinsics_settings)


@dataclass
class GeometryTable:
    rows: dict = field(default_factory=dict)       # method -> metric -> mean over scenes (cameras: pooled pairs)
    per_scene: list = field(default_factory=list)  # [{"scene": name, method: {metric: value}}]
    stages: dict = field(default_factory=dict)     # solver stage -> list of seconds per scene (cumulative)
    threads: int = 0                               # torch threads the solver ran with

    def markdown(self, per_scene: bool = True) -> str:
        """One table: the mean rows ("model", "identity", "oracle"), then, with per_scene, one row per scene and
        method ("model · scene_1000"). Camera columns and δ1 in percent, AbsRel a fraction, Acc / Comp /
        Chamfer in the truth's units (the first camera's frame at VGGT's scale)."""
        lines = ["| method | " + " | ".join(h for h, _ in COLUMNS.values()) + " |", "|---" * (len(COLUMNS) + 1) + "|"]

        def row(label: str, r: dict) -> str:
            cells = ["-" if not isinstance(r.get(k), (int, float)) or not math.isfinite(r[k]) else fmt.format(r[k])
                     for k, (_, fmt) in COLUMNS.items()]
            return f"| {label} | " + " | ".join(cells) + " |"

        lines += [row(m, self.rows[m]) for m in METHODS if m in self.rows]
        if per_scene:
            lines += [row(f"{m} · {s['scene']}", s[m]) for s in self.per_scene for m in METHODS if m in s]
        if self.stages:
            lines += ["", f"camera solver (distill.camera_solver), what accuracy costs in time ({self.threads} torch "
                          "thread(s); median seconds per scene, cumulative):", "",
                      "| stage | AUC@30 | RRA@15 | FoV err (°) | seconds |", "|---|---|---|---|---|"]
            for m, stage in SOLVER_ROWS.items():
                r = self.rows.get(m)
                if r is None:
                    continue
                sec = float(np.median(self.stages[stage])) if self.stages.get(stage) else 0.0
                lines.append(f"| {stage} ({m}) | {r['auc30']:.1f} | {r['rra15']:.1f} | "
                             f"{r['fov_err']:.1f} | {sec:.2f} |")
        if "colmap" in self.rows:
            r = self.rows["colmap"]
            lines += ["", f"colmap registered {r['registered']} of {r['views']} views (a pair with an unregistered "
                          "view counts as failed); it gives no depth or points"]
        return "\n".join(lines)


def _predict(model, images: Tensor, device: str) -> dict:
    """The model's cameras [S, 3, 4], depth [S, H, W] and world points [S, H, W, 3] (None for a head it lacks)."""
    from model import decode_pose
    from model.nvs import VGGTNVS

    H, W = images.shape[-2:]
    x = images[None].to(device)
    out = model(x, heads={"camera", "depth", "point"}) if isinstance(model, VGGTNVS) else model(x)
    pred = {"E": None, "K": None, "depth": None, "points": None}
    if "pose_enc" in out:
        pred["E"], pred["K"] = decode_pose(out["pose_enc"][0].float(), (H, W))
    if "depth" in out:
        pred["depth"] = out["depth"][0, ..., 0]
    if "world_points" in out:
        pred["points"] = out["world_points"][0]
    return {k: None if v is None else v.detach().to("cpu", F64) for k, v in pred.items()}


def fov_error_deg(K_pred: Tensor, K_true: Tensor, width: int) -> float:
    """Mean |predicted - true| horizontal field of view, 2 atan(W / 2 fx), in degrees over the views whose
    predicted K is finite (NaN when none is); K_pred, K_true [S, 3, 3] in pixels of images `width` wide. A metric
    (a float), not a loss."""
    fp = 2 * torch.atan(width / 2 / K_pred[:, 0, 0].to(F64))
    ft = 2 * torch.atan(width / 2 / K_true[:, 0, 0].to(F64))
    err = torch.rad2deg((fp - ft).abs())
    err = err[torch.isfinite(err)]
    return float(err.mean()) if err.numel() else float("nan")


def _identity(sample: dict) -> dict:
    """What knowing nothing gives: every camera at the first one's pose, the median true depth everywhere, and
    that depth unprojected by the true K from the first camera."""
    from model import depth_to_world_points

    depth_true, valid = sample["depth"].to(F64), sample["valid"]
    S = depth_true.shape[0]
    E = torch.eye(3, 4, dtype=F64).repeat(S, 1, 1)
    z = float(_median(depth_true[valid])) if valid.any() else 1.0
    depth = torch.full_like(depth_true, z)
    return {"E": E, "K": None, "depth": depth, "points": depth_to_world_points(depth, sample["K"].to(F64), E)}


def _score(pred: dict, sample: dict, has_depth: bool, max_points: int, seed: int) -> tuple[dict, tuple]:
    """Every metric of one method on one scene, and its pair errors (for pooling)."""
    E_true = sample["cam_from_world"].to(F64)
    row: dict = {}
    if pred["E"] is not None:
        rot, trans = relative_pose_errors(pred["E"], E_true)
        row |= pose_metrics(rot, trans)
    else:
        rot = trans = torch.empty(0, dtype=F64)
        row |= {k: float("nan") for k in CAMERA_KEYS}
    row["fov_err"] = fov_error_deg(pred["K"], sample["K"], sample["images"].shape[-1]) if pred.get("K") is not None \
        else float("nan")
    valid = sample["valid"]
    if has_depth and pred["depth"] is not None:
        row |= depth_metrics(pred["depth"], sample["depth"], valid)
    else:
        row |= {k: float("nan") for k in DEPTH_KEYS}
    if has_depth and pred["points"] is not None:
        pts = pred["points"]
        m = valid & torch.isfinite(pts).all(-1)
        row |= point_metrics(pts[m], sample["points"].to(F64)[m], max_points=max_points, seed=seed)
    else:
        row |= {k: float("nan") for k in POINT_KEYS}
    return row, (rot, trans)


@torch.no_grad()
def evaluate_geometry(model, data_path, settings: GeometrySettings | None = None, device: str = "cpu",
                      progress: bool = True, matcher=None, solver=None) -> GeometryTable:
    """Evaluate cameras, depth and points of `model` (a model.VGGT or model.nvs.VGGTNVS, or None for the
    baselines alone) on every scene under `data_path` (distill render-dataset output, or one scene folder),
    against the "identity" and "oracle" baselines; see the module docstring for the metrics. Each scene's
    first `settings.views` views (all when fewer) are taken in the first view's frame at VGGT's scale
    (`distill.data.make_sample`)."""
    from tqdm import tqdm

    from .data.sampling import load_scenes, make_sample

    st = settings or GeometrySettings()
    if st.views < 2:
        raise DistillError(f"views: camera pairs need at least 2 views per scene, got {st.views}")
    if st.max_points < 1:
        raise DistillError(f"max_points: expected a positive number, got {st.max_points}")
    if st.max_scenes < 0:
        raise DistillError(f"max_scenes: expected 0 (all) or a positive number, got {st.max_scenes}")
    patch = model.config.patch_size if model is not None else st.patch_size
    scenes = load_scenes(Path(data_path), patch, st.max_scenes, st.allow_outside)
    if model is not None:
        model = model.to(device).eval()
    if st.cameras not in ("solved", "head") or st.intrinsics not in ("model", "true"):
        raise DistillError(f"cameras={st.cameras!r} / intrinsics={st.intrinsics!r}: use cameras solved or head, "
                           "intrinsics model or true")
    solving = model is not None and matcher is not None and st.cameras == "solved"
    methods = [m for m in METHODS if (not m.startswith("model") or model is not None) and (m != "colmap" or st.colmap)
               and (m in ("model", "colmap", "identity", "oracle") or solving)]
    if solving:
        table_threads = torch.get_num_threads()
        matcher = matcher.to(device).eval()
    registered: list[int] = []
    table = GeometryTable()
    pairs: dict = {m: ([], []) for m in methods}
    sums: dict = {m: {} for m in methods}
    for si, scene in enumerate(tqdm(scenes, desc="eval-geometry", unit="scene", disable=not progress)):
        n = scene.images.shape[0]
        if n < 2:
            raise DistillError(f"{scene.name}: has {n} view; camera pairs need at least 2")
        views = list(range(min(st.views, n)))
        sample = make_sample(scene, views, len(views))
        has_depth = bool(sample["has_depth"])
        truth = {"E": sample["cam_from_world"].to(F64), "K": sample["K"].to(F64), "depth": sample["depth"].to(F64),
                 "points": sample["points"].to(F64)}
        preds = {"identity": _identity(sample), "oracle": truth}
        if model is not None:
            preds["model"] = _predict(model, sample["images"], device)
            if st.intrinsics == "true" and not solving:
                preds["model"]["K"] = sample["K"].to(F64)
        if solving:
            from .camera_solver import given_intrinsics_settings, solve_cameras
            from .correspondence import describe

            head = preds["model"]
            K0 = sample["K"].to(F64) if st.intrinsics == "true" else head["K"]
            t0 = time.perf_counter()
            desc = describe(model, matcher, sample["images"].to(device)).cpu()
            t_desc = time.perf_counter() - t0
            sol = solve_cameras(desc, head["depth"].float(), K0.float(), head["E"].float(),
                                float(matcher.temperature.detach()), given_intrinsics_settings(solver)
                                if st.intrinsics == "true" else solver)
            sec = {x.name: x.seconds for x in sol.stages}
            table.stages.setdefault("head", []).append(0.0)
            table.stages.setdefault("pnp", []).append(t_desc + sec["match"] + sec["pnp"])
            table.stages.setdefault("ba", []).append(t_desc + sum(x.seconds for x in sol.stages))
            preds["model · head"] = head
            preds["model · pnp"] = head | {"E": sol.pnp_cam_from_world.to(F64), "K": K0}
            # the solved geometry: the solved cameras and each view's depth at its solved scale (the per-frame depth
            # metrics do not change; the per-scene ones say how well the views' depths now agree in scale)
            preds["model"] = head | {"E": sol.cam_from_world.to(F64), "K": sol.K.to(F64),
                                     "depth": head["depth"] * sol.depth_scales.to(head["depth"])[:, None, None]}
        if st.colmap:
            from .sfm import colmap_cameras

            sfm = colmap_cameras(sample["images"], seed=st.seed + si)
            preds["colmap"] = {"E": sfm.cam_from_world, "K": sfm.K, "depth": None, "points": None}
            registered.append(sfm.registered)
        scene_row = {"scene": scene.name, "views": len(views)}
        for m in methods:
            r, (rot, trans) = _score(preds[m], sample, has_depth, st.max_points, st.seed + si)
            scene_row[m] = r
            pairs[m][0].append(rot)
            pairs[m][1].append(trans)
            for k in INTRINSIC_KEYS + DEPTH_KEYS + POINT_KEYS:
                if math.isfinite(r[k]):
                    sums[m].setdefault(k, []).append(r[k])
        table.per_scene.append(scene_row)
    for m in methods:
        rot, trans = torch.cat(pairs[m][0]), torch.cat(pairs[m][1])
        row = pose_metrics(rot, trans) if rot.numel() else {k: float("nan") for k in CAMERA_KEYS}
        row |= {k: float(np.mean(sums[m][k])) if sums[m].get(k) else float("nan")
                for k in INTRINSIC_KEYS + DEPTH_KEYS + POINT_KEYS}
        row["pairs"] = int(rot.numel())
        if m == "colmap":
            row["registered"] = sum(registered)
            row["views"] = sum(s["views"] for s in table.per_scene)
            for s, n in zip(table.per_scene, registered):
                s["colmap"]["registered"] = n
        table.rows[m] = row
    if solving:
        table.threads = table_threads
    return table
