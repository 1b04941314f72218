"""Evaluation of novel views on held-out scenes: PSNR / SSIM to ground truth, consistency with the teacher, TSED.

One table, three methods: the model's generated views, the teacher render alone (the reprojection of the
geometry into the target camera), and the nearest source view warped by its depth; for a model that blends
warped source pixels (config nvs_warp) a row generator_only scores its generated colour before the blend; with oracle geometry a
row true_depth_warp gives the ceiling of any warp: the source views sampled by the true target depth,
averaged over the sources whose true depth confirms the point (black where none does; no TSED, the path
has no true depth). A model with nvs_condition="reprojection" is given the teacher's reprojection as its
target-frame input, built from the same geometry (so what it is scored against in consistency is what it saw).
Columns, all against the true target image unless said otherwise:
- psnr, ssim: whole image; SSIM with the standard 11x11 Gaussian window (sigma 1.5, kornia).
- psnr_visible, psnr_disoccluded: on the pixels the reprojection of the geometry covers (the teacher's valid
  pixels: hit, away from silhouettes and depth edges) and on the rest (what no source view shows, and edges).
- psnr_object: on the object pixels (the true target depth lifted into the scene's world lies above the ground
  plane, z > 0.01); for procedural scenes (distill render-dataset) only, where the ground is z = 0.
- consistency_psnr: against the teacher render on its valid (visible) pixels: agreement with the geometry,
  not accuracy.
- lpips: LPIPS (AlexNet, v0.1; distill.lpips) of the whole image, lower is closer; "-" with a footnote when no
  weights are given (--lpips-weights or DISTILL_LPIPS_WEIGHTS) or installed.
- tsed: the fraction of neighbouring views along a camera path that are epipolar-consistent: SIFT matches
  between the two views, the fundamental matrix from their known cameras; a pair counts when it has >= 10
  matches and a median symmetric epipolar distance < 2 px (Yu et al., "Long-term photometric consistent NVS").
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from . import metrics
from .errors import DistillError
from .losses import psnr
from .lpips import load_lpips

METHODS = ("model", "generator_only", "teacher", "nearest_warp", "true_depth_warp")
COLUMNS = ("psnr", "psnr_visible", "psnr_disoccluded", "psnr_object", "ssim", "lpips", "consistency_psnr", "tsed")
_HEADERS = {"psnr": "PSNR (dB)", "psnr_visible": "visible", "psnr_disoccluded": "disoccluded",
            "psnr_object": "objects", "ssim": "SSIM", "lpips": "LPIPS", "consistency_psnr":
            "consistency PSNR (dB, visible)", "tsed": "TSED"}
LPIPS_ABSENT = ("LPIPS: absent (no weights; pass --lpips-weights or set DISTILL_LPIPS_WEIGHTS to torchvision's "
                "AlexNet and lpips' v0.1 alex.pth, see distill/lpips.py)")
OBJECT_HEIGHT = 0.01  # procedural scenes: pixels whose true surface point is this far above the ground


@dataclass
class EvalSettings:
    source_views: int = 4
    target_views: int = 4
    path_steps: int = 3           # cameras per source pair along the TSED path
    geometry: str = "predicted"   # the teacher's geometry, one of GEOMETRIES
    cameras: str = "solved"       # predicted geometry's cameras: 'solved' (distill.camera_solver, with a match
    #                               head) or 'head' (the camera head's)
    seed: int = 0
    max_scenes: int = 0
    # the frame the held-out target cameras are given in: "data" (as the dataset has them: the first source's frame
    # at the data's scale) or "scaled" (moved into the frame of the cameras the geometry carries: their translations
    # over the least-squares scale of those cameras' centres onto the true source centres, the first source being
    # the origin of both; the evaluation alignment that pose-free view synthesis applies, scale only)
    target_frame: str = "data"
    tsed_min_matches: int = 10
    tsed_max_sed_px: float = 2.0
    lpips_weights: str | None = None   # "A,B" files or folders (distill.lpips.find_weights); None: env or installed
    allow_outside: bool = False        # read files a transforms.json names outside its scene folder


@dataclass
class EvalTable:
    rows: dict = field(default_factory=dict)   # method -> metric -> mean
    per_scene: list = field(default_factory=list)
    frame_scales: list = field(default_factory=list)   # target_frame "scaled": each scene's frame_scale

    def markdown(self) -> str:
        cols = COLUMNS
        lines = ["| method | " + " | ".join(_HEADERS[c] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for m in (m for m in METHODS if m in self.rows):
            r = self.rows[m]
            cells = [("-" if c not in r or not math.isfinite(r[c]) else
                      f"{r[c]:.3f}" if c in ("ssim", "lpips", "tsed") else f"{r[c]:.2f}") for c in cols]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        if not any("lpips" in r for r in self.rows.values()):
            lines += ["", LPIPS_ABSENT]
        return "\n".join(lines)


# the teacher's geometry: the model's depth and cameras ("predicted"), the dataset's ("oracle"), or one of each, to
# tell apart what each costs the generated views: "depth" = the model's depth in the dataset's cameras (at per-view
# scales fitted to the match head's correspondences under those cameras, as the demo's default does; one
# normalisation factor without a match head), "cameras" = the dataset's depth in the model's cameras (solved, or
# the head's)
GEOMETRIES = ("predicted", "oracle", "depth", "cameras")


def ssim(a: Tensor, b: Tensor) -> float:
    """a, b [N, 3, H, W] in [0, 1]: the standard 11x11 Gaussian window (sigma 1.5; distill.metrics.ssim), mean
    over the images."""
    return metrics.ssim(a, b, 11)


def object_masks(scene, views: list[int]) -> Tensor | None:
    """[V, H, W] bool: the pixels of `views` of a procedural scene (ground plane z = 0, z up) whose true surface
    point lies above the ground (objects); None for a scene without depth."""
    from model import depth_to_world_points

    if scene.depth is None:
        return None
    idx = torch.tensor(views)
    d = scene.depth[idx].double()
    pts = depth_to_world_points(d, scene.K[idx], scene.cam_from_world[idx][:, :3])
    return (d > 0) & (pts[..., 2] > OBJECT_HEIGHT)


def _is_procedural(data_path: Path, name: str) -> bool:
    import json

    for p in (data_path / name / "transforms.json", data_path / "transforms.json"):
        if p.is_file():
            try:
                return "shapes" in (json.loads(p.read_text()).get("vggt_distill") or {})
            except (OSError, ValueError, AttributeError):
                return False
    return False


def fundamental(K1: Tensor, E1: Tensor, K2: Tensor, E2: Tensor) -> np.ndarray:
    """F with x2^T F x1 = 0 for pixels x1 of camera 1 and x2 of camera 2 (K [3, 3], cam_from_world [3, 4])."""
    K1, E1, K2, E2 = (t.double() for t in (K1, E1, K2, E2))
    R = E2[:, :3] @ E1[:, :3].T
    t = E2[:, 3] - R @ E1[:, 3]
    tx = torch.tensor([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=torch.float64)
    F = torch.linalg.inv(K2).T @ tx @ R @ torch.linalg.inv(K1)
    return F.numpy()


def symmetric_epipolar_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """x1, x2 [M, 2] pixels -> [M] mean of the two point-to-epipolar-line distances (px)."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    l2 = h1 @ F.T   # lines in image 2
    l1 = h2 @ F     # lines in image 1
    num = np.abs((h2 * l2).sum(1))
    d2 = num / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-12)
    d1 = num / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
    return 0.5 * (d1 + d2)


def tsed(images: Tensor, K: Tensor, cam_from_world: Tensor, min_matches: int = 10, max_sed: float = 2.0) -> float:
    """images [M, 3, H, W] along a path with cameras K [M, 3, 3], cam_from_world [M, 3, 4] -> fraction of
    consistent neighbouring pairs (nan for fewer than two views). SIFT + Lowe's ratio test (0.8)."""
    import cv2

    if images.shape[0] < 2:
        return float("nan")
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    feats = []
    for img in images:
        grey = (img.detach().float().mean(0).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        feats.append(sift.detectAndCompute(grey, None))
    ok = 0
    for i in range(len(feats) - 1):
        (k1, d1), (k2, d2) = feats[i], feats[i + 1]
        if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
            continue
        good = [m for m, n in matcher.knnMatch(d1, d2, k=2) if m.distance < 0.8 * n.distance]
        if len(good) < min_matches:
            continue
        x1 = np.array([k1[m.queryIdx].pt for m in good]) - 0.5  # OpenCV keypoints: pixel-corner origin
        x2 = np.array([k2[m.trainIdx].pt for m in good]) - 0.5
        F = fundamental(K[i], cam_from_world[i], K[i + 1], cam_from_world[i + 1])
        if np.median(symmetric_epipolar_distance(F, x1, x2)) < max_sed:
            ok += 1
    return ok / (len(feats) - 1)


def frame_scale(cam_from_world: Tensor, true_cam_from_world: Tensor) -> float:
    """The scale k that puts the camera centres of cam_from_world [S, 3, 4] onto the true ones (least squares,
    about the first camera, the origin of both frames): true centre ~ k x centre. 1 where the centres do not
    determine it (all at the first camera's)."""
    def centres(E: Tensor) -> Tensor:
        R, t = E[:, :, :3].double(), E[:, :, 3:].double()
        c = -(R.transpose(1, 2) @ t)[..., 0]
        return c - c[0]
    c, ct = centres(cam_from_world), centres(true_cam_from_world)
    den = float((c * c).sum())
    k = float((c * ct).sum()) / den if den > 1e-12 else 1.0
    return k if math.isfinite(k) and k > 1e-6 else 1.0


def _nearest_warp(batch: dict, out: dict, target_K: Tensor, target_E: Tensor, geometry: str,
                  cameras: tuple[Tensor, Tensor, Tensor] | None = None, given: tuple | None = None) -> Tensor:
    """The source view nearest each target (camera centres), its depth as a mesh, rendered there: [T, 3, H, W].
    `given`: (depth [S, H, W], (K, cam_from_world)) of a mixed geometry ("depth", "cameras")."""
    from renderers import Camera

    from .geometry import GeometryError, GeometrySource, mesh_from_depth
    from .teacher import teacher_render

    images = batch["images"][0].detach().float().cpu()                     # [S, 3, H, W]
    S, _, H, W = images.shape
    if given is not None:
        depth, conf = given[0].float().cpu(), None
        cams = Camera(given[1][0].float().cpu(), given[1][1].float().cpu(), W, H)
    elif geometry == "predicted":
        src = GeometrySource.from_vggt({k: out[k] for k in ("pose_enc", "depth", "depth_conf")}, images[None])
        depth, cams, conf = src.depth, src.cameras, src.confidence
        if cameras is not None:  # the solved cameras (K [S, 3, 3], cam_from_world [S, 3, 4], depth scales [S])
            cams = Camera(cameras[0].float().cpu(), cameras[1].float().cpu(), W, H)
            depth = depth * cameras[2].float().cpu()[:, None, None]
    else:
        depth, conf = batch["depth"][0].float().cpu(), None
        cams = Camera(batch["K"][0].float().cpu(), batch["cam_from_world"][0].float().cpu(), W, H)
    target = Camera(target_K.float(), target_E.float(), W, H)
    d = torch.cdist(target.centers, cams.centers)                          # [T, S]
    outs = torch.zeros(len(target), 3, H, W)
    for t in range(len(target)):
        s = int(d[t].argmin())
        try:
            mesh = mesh_from_depth(depth[s:s + 1], cams[s:s + 1] if cams.batched else cams,
                                   None if conf is None else conf[s:s + 1], images[s:s + 1].permute(0, 2, 3, 1))
        except GeometryError:
            continue
        r = teacher_render(mesh, target[t])
        outs[t] = r.rgb.permute(2, 0, 1)
    return outs


def _true_depth_warp(batch: dict) -> Tensor:
    """The sources sampled by the true depth of each held-out target, averaged over those whose true depth
    confirms the point (model.warp): [T, 3, H, W], 0 where no source sees it."""
    from model.warp import warp_sources

    res = warp_sources(batch["images"].float(), batch["K"], batch["cam_from_world"], batch["target_K"],
                       batch["target_cam_from_world"], batch["target_depth"].float(), batch["depth"].float())
    vis = (res.usable & (res.agreement.abs() < 0.5)).float()[:, :, :, None]   # [B, T, S, 1, H, W]
    return ((res.colour * vis).sum(2) / vis.sum(2).clamp_min(1.0))[0].cpu()


@torch.no_grad()
def evaluate(model, data_path, settings: EvalSettings | None = None, device: str = "cpu",
             progress: bool = True, matcher=None) -> EvalTable:
    """Evaluate `model` (a model.nvs.VGGTNVS) on every scene under `data_path` (distill render-dataset output).
    matcher: the match head; with geometry "predicted" and cameras "solved" the model's cameras are solved from its
    correspondences and depth (distill.camera_solver) instead of the camera head's.
    progress: a bar of the scenes on stderr, under it one of the current scene's steps (and notes on stderr)."""
    from tqdm import tqdm

    from model import decode_pose
    from model.cameras import interpolate_cameras

    from .teacher import reproject, reproject_outputs
    from .data.sampling import collate, load_scenes, make_sample

    st = settings or EvalSettings()
    if st.geometry not in GEOMETRIES:
        raise DistillError(f"geometry: expected one of {', '.join(GEOMETRIES)}, got {st.geometry!r}")
    if st.cameras not in ("solved", "head"):
        raise DistillError(f"cameras: expected 'solved' or 'head', got {st.cameras!r}")
    if st.target_frame not in ("data", "scaled"):
        raise DistillError(f"target_frame: expected 'data' or 'scaled', got {st.target_frame!r}")
    scenes = load_scenes(Path(data_path), model.config.patch_size, st.max_scenes, st.allow_outside)
    need = st.source_views + st.target_views
    short = [s.name for s in scenes if s.images.shape[0] < need]
    if len(short) == len(scenes):
        raise DistillError(f"data: no scene has the {need} views a sample needs (source_views + target_views); "
                           "ask for fewer or render more")
    if short and progress:  # stderr: stdout stays for the table
        print(f"eval: {len(short)} scene(s) with fewer than {need} views left out ({', '.join(short[:3])}...)",
              file=sys.stderr)
    lp = load_lpips(st.lpips_weights)
    g = torch.Generator().manual_seed(st.seed)
    model = model.to(device).eval()
    conditioned = getattr(model.config, "nvs_condition", "rays") == "reprojection"
    sums: dict = {m: {} for m in METHODS}
    table = EvalTable()
    usable = [s for s in scenes if s.images.shape[0] >= need]
    bar = tqdm(total=len(usable), desc="eval", unit="scene", file=sys.stderr, disable=not progress,
               dynamic_ncols=True)
    for si, scene in enumerate(scenes):
        if scene.images.shape[0] < need:
            continue
        # a bar of this scene's steps under the scenes' bar: the forward pass, the warp baseline, each method's
        # metrics (TSED's SIFT matching is the slow part)
        steps = tqdm(total=2 + len(METHODS), desc=f"  {scene.name}", unit="step", file=sys.stderr, leave=False,
                     disable=not progress, dynamic_ncols=True)
        steps.set_postfix_str("model")
        # each scene's own views, drawn as distill.data.ViewSampler draws them (one scene index, then an order)
        torch.randint(len(scenes), (1,), generator=g)
        views = torch.randperm(scene.images.shape[0], generator=g)[:need].tolist()
        sample = make_sample(scene, views, st.source_views)
        batch = collate([sample], torch.device(device))
        H, W = batch["images"].shape[-2:]
        # held-out targets, then a path through the source cameras for TSED, in one forward pass
        pE, pK = interpolate_cameras(batch["cam_from_world"][0].cpu(), batch["K"][0].cpu(), st.path_steps)
        tK = torch.cat([batch["target_K"][0].cpu(), pK])
        tE = torch.cat([batch["target_cam_from_world"][0].cpu(), pE])
        tK_, tE_ = tK[None].to(device), tE[None].to(device)
        # the geometry: the dataset's (oracle) or the model's own from a pass over the sources alone (with targets
        # the joint attention changes the source outputs); teacher, reprojection input and warp share it
        solved_cams, warp_geo = None, None
        if st.geometry == "oracle":
            known, given_depth = (batch["K"], batch["cam_from_world"]), batch["depth"]
            rep = reproject(batch["images"], batch["depth"], batch["K"], batch["cam_from_world"], tK_, tE_)
            geo = None
        else:
            geo = model(batch["images"], heads={"camera", "depth"})
            E_p, K_p = decode_pose(geo["pose_enc"].float(), (H, W))
            known, given_depth = (K_p, E_p), geo["depth"][..., 0].float()
            desc = None
            if matcher is not None:
                from .correspondence import describe
                desc = describe(model, matcher, batch["images"][0]).cpu()
            if st.geometry == "depth":
                from renderers import Camera

                from .camera_solver import depth_scale_for, fit_depth_to_cameras
                true_cams = Camera(batch["K"][0].float().cpu(), batch["cam_from_world"][0].float().cpu(), W, H)
                d = given_depth[0].cpu()
                k = (fit_depth_to_cameras(desc, d, true_cams, float(matcher.temperature.detach()))
                     if desc is not None else torch.full((d.shape[0],), depth_scale_for(d, true_cams)))
                given_depth = (d * k[:, None, None])[None].to(device)
                known = (batch["K"], batch["cam_from_world"])
                warp_geo = (given_depth[0].cpu(), (batch["K"][0], batch["cam_from_world"][0]))
                rep = reproject(batch["images"], given_depth, known[0], known[1], tK_, tE_)
            elif desc is not None and st.cameras == "solved":
                from .camera_solver import solve_cameras
                sol = solve_cameras(desc, given_depth[0].cpu(), K_p[0].cpu(), E_p[0].cpu(),
                                    float(matcher.temperature.detach()))
                known = (sol.K[None].to(device), sol.cam_from_world[None].to(device))
                solved_cams = (sol.K, sol.cam_from_world, sol.depth_scales)
                # each view's depth at the solved scale, as solve_geometry gives it
                given_depth = given_depth * sol.depth_scales.to(given_depth)[None, :, None, None]
            if st.geometry == "cameras":  # the dataset's depth under the model's cameras
                given_depth = batch["depth"].float()
                warp_geo = (given_depth[0].cpu(), (known[0][0].cpu(), known[1][0].cpu()))
            if st.target_frame == "scaled":
                k = frame_scale(known[1][0].cpu(), batch["cam_from_world"][0].cpu())
                table.frame_scales.append(k)
                tE = tE.clone()
                tE[:, :, 3] /= k
                tE_ = tE[None].to(device)
            if st.geometry != "depth":
                rep = (reproject(batch["images"], given_depth, known[0], known[1], tK_, tE_)
                       if solved_cams is not None or st.geometry == "cameras" else
                       reproject_outputs(geo, batch["images"], tK_, tE_))
            elif st.target_frame == "scaled":
                rep = reproject(batch["images"], given_depth, known[0], known[1], tK_, tE_)
        kwargs = {"target_reprojection": rep.to(device).model_input(), "source_depth": given_depth} \
            if conditioned else {}
        # a rays-only nvs_warp model warps by the data's cameras with oracle geometry and by its own otherwise
        out = model(batch["images"], target_cameras=(tK_, tE_),
                    source_cameras=known if (conditioned or st.geometry != "predicted") else None, **kwargs)
        if geo is None:
            geo = out
        steps.update()
        steps.set_postfix_str("nearest warp")
        T = st.target_views
        gen = out["rgb"][0].float().cpu()                                  # [T + P, 3, H, W]
        methods = [("model", gen)]
        if "rgb_generated" in out:
            methods.append(("generator_only", out["rgb_generated"][0].float().cpu()))
        t_rgb, t_valid = rep.rgb[0].float().cpu(), rep.valid[0].cpu()
        warp = _nearest_warp(batch, geo, tK, tE, st.geometry, solved_cams, warp_geo)
        steps.update()
        gt = batch["target_images"][0].float().cpu()
        objects = object_masks(scene, views[st.source_views:]) if _is_procedural(Path(data_path), scene.name) \
            else None
        scene_row = {"scene": scene.name}
        methods += [("teacher", t_rgb), ("nearest_warp", warp)]
        if st.geometry == "oracle" and bool(batch["has_depth"].all()):
            methods.append(("true_depth_warp", _true_depth_warp(batch)))
        vis = t_valid[:T]
        steps.total = 2 + len(methods)
        for name, imgs in methods:
            steps.set_postfix_str(f"metrics: {name}")
            r = {"psnr": float(psnr(imgs[:T], gt)), "psnr_visible": float(psnr(imgs[:T], gt, vis)),
                 "psnr_disoccluded": float(psnr(imgs[:T], gt, ~vis)),
                 "psnr_object": float(psnr(imgs[:T], gt, objects)) if objects is not None else float("nan"),
                 "ssim": ssim(imgs[:T], gt),
                 "lpips": float(lp(imgs[:T].float(), gt.float()).mean()) if lp is not None else float("nan"),
                 "consistency_psnr": (float(psnr(imgs[:T], t_rgb[:T], vis)) if name != "teacher"
                                      else float("nan")),
                 "tsed": (tsed(imgs[T:], tK[T:], tE[T:], st.tsed_min_matches, st.tsed_max_sed_px)
                          if imgs.shape[0] > T + 1 else float("nan"))}
            scene_row[name] = r
            for k, v in r.items():
                if math.isfinite(v):
                    sums[name].setdefault(k, []).append(v)
            steps.update()
        steps.close()
        bar.update()
        table.per_scene.append(scene_row)
    bar.close()
    table.rows = {m: {k: float(np.mean(v)) for k, v in d.items()} for m, d in sums.items() if d}
    return table
