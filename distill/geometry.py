"""Geometry sources (VGGT predictions or a rendered dataset's truth) and depth → mesh: per-view grids, fused meshes."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from renderers import Camera, Material, Mesh

from .errors import DistillError


class GeometryError(DistillError):
    """Depth, confidence or cameras that cannot make a mesh (empty, all filtered away, wrong shapes)."""


# ----------------------------------------------------------------------------- checks

def _tensor(x, name: str, dtype=torch.float32) -> torch.Tensor:
    if x is None:
        raise GeometryError(f"{name}: got None; pass an array")
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(dtype).cpu()


def _check(t: torch.Tensor, name: str, shape: Sequence[int | None], hint: str) -> None:
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise GeometryError(f"{name}: expected shape {want}, got {list(t.shape)}; {hint}")


MAX_COORDINATE = 1e12  # float32 squares of larger lengths overflow (3.4e38) before a scale can be taken


def _check_magnitude(largest: torch.Tensor, name: str, what: str) -> None:
    """Refuse a non-finite or too large `largest` |value| of a length entering the geometry."""
    v = float(largest)
    if not v <= MAX_COORDINATE:  # also NaN
        raise GeometryError(f"{name}: a {what} of {v:.3g} is beyond {MAX_COORDINATE:.0e} (float32 geometry "
                            "overflows); express the scene in smaller units (e.g. metres)")


def _check_cameras(cameras: Camera, S: int, H: int, W: int, name: str = "cameras") -> None:
    if not isinstance(cameras, Camera):
        raise GeometryError(f"{name}: expected renderers.Camera, got {type(cameras).__name__}")
    if len(cameras) != S or cameras.width != W or cameras.height != H:
        raise GeometryError(f"{name}: {len(cameras)} cameras of {cameras.width}x{cameras.height} for {S} depth "
                            f"maps of {W}x{H}; pass one camera per view with the depth maps' size")


def unproject(depth: torch.Tensor, cameras: Camera) -> torch.Tensor:
    """depth [S, H, W] z-depth → world points [S, H, W, 3] (pixel centres at integer coordinates).

    Differentiable in depth (the cameras are constants); float32, or float64 for float64 depth."""
    S, H, W = depth.shape
    dt = torch.float64 if depth.dtype == torch.float64 else torch.float32
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, -1, 3)           # [1, HW, 3]
    K = cameras.K.detach().to(dt)
    rays = pix @ torch.linalg.inv(K).transpose(1, 2)                                 # [S, HW, 3]
    pc = rays * depth.to(dt).reshape(S, -1, 1)
    R, t = cameras.cam_from_world.detach()[:, :, :3].to(dt), cameras.cam_from_world.detach()[:, :, 3].to(dt)
    pw = (pc - t[:, None, :]) @ R                                                    # R^T (x - t)
    return pw.reshape(S, H, W, 3)


# ----------------------------------------------------------------------------- pose decoding

def decode_pose_encoding(pose_enc: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """pose_enc [S, 9] (t, quaternion XYZW, fov_h, fov_w) → (cam_from_world [S, 3, 4], K [S, 3, 3]) in fp32, by
    model.decode_pose (principal point at (W/2, H/2) as VGGT places it)."""
    from model import decode_pose

    cam_from_world, K = decode_pose(pose_enc.float(), (height, width))
    return cam_from_world.float(), K.float()


def _orthonormalise(R: torch.Tensor) -> torch.Tensor:
    U, _, Vh = torch.linalg.svd(R.double())
    d = torch.sign(torch.linalg.det(U @ Vh))
    U = U.clone()
    U[..., :, -1] *= d[..., None]
    return (U @ Vh).float()


def rotation_angle_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations A, B [..., 3, 3] in degrees: atan2 of the sine and cosine of A^T B's
    angle (accurate near 0, unlike acos of the trace)."""
    M = A.transpose(-1, -2) @ B
    cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    axis = torch.stack((M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]), -1)
    sin = axis.norm(dim=-1) / 2.0
    return torch.rad2deg(torch.atan2(sin, cos))


# ----------------------------------------------------------------------------- sources

@dataclass(frozen=True)
class GeometrySource:
    """Cameras, depth and confidence of S views in one frame: world = the first camera, VGGT's scale.

    images: [S, H, W, 3] sRGB in [0, 1] (channels-last, like renderer outputs).
    cameras: Camera with S cameras of W x H, OpenCV.
    depth: [S, H, W] z-depth, 0 where invalid.  confidence: [S, H, W] >= 0 (VGGT's depth_conf; 1 for the oracle).
    points: [S, H, W, 3] world points (VGGT's point head, or depth unprojected).
    canonical_from_world: [4, 4] similarity taking the input's world frame into this one (identity for VGGT).
    """

    images: torch.Tensor
    cameras: Camera
    depth: torch.Tensor
    confidence: torch.Tensor
    points: torch.Tensor
    canonical_from_world: torch.Tensor
    kind: str = "oracle"

    @property
    def valid(self) -> torch.Tensor:  # [S, H, W] bool
        return self.depth > 0

    @property
    def scale(self) -> float:
        """Length of one input world unit in this frame."""
        return float(torch.linalg.det(self.canonical_from_world[:3, :3].double()).abs() ** (1 / 3))

    @classmethod
    def oracle(cls, images, cameras: Camera, depths, masks=None, *, normalize: bool = True) -> "GeometrySource":
        """Ground truth of a rendered dataset: images [S, H, W, 3], depths [S, H, W] z (0 = no hit), masks [S, H, W].

        normalize: move the world to the first camera and scale it so that the mean distance of valid points
        to the origin is 1 (VGGT's canonical frame); `to_canonical` maps other cameras of the input world.
        """
        depth = _tensor(depths, "depths")
        _check(depth, "depths", (None, None, None), "pass z-depth maps [S, H, W]")
        S, H, W = depth.shape
        imgs = _tensor(images, "images")
        _check(imgs, "images", (S, H, W, 3), "pass sRGB images [S, H, W, 3] in [0, 1], one per depth map")
        _check_cameras(cameras, S, H, W)
        valid = torch.isfinite(depth) & (depth > 0)
        if masks is not None:
            m = _tensor(masks, "masks", torch.bool)
            _check(m, "masks", (S, H, W), "pass one bool mask per depth map")
            valid &= m
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        if not valid.any():
            raise GeometryError("depths: no valid pixel (all 0, negative, non-finite or masked out); "
                                "render the dataset with depth and check the masks")
        _check_magnitude(depth.amax(), "depths", "depth")
        _check_magnitude(cameras.cam_from_world.detach()[..., 3].abs().amax(), "cameras",
                         "camera translation (cam_from_world[:, :, 3])")
        T = torch.eye(4)
        if normalize:
            c0 = torch.cat([cameras.cam_from_world[0].detach().float(), torch.tensor([[0.0, 0, 0, 1]])])  # [4, 4]
            pts0 = unproject(depth, cameras)[valid] @ c0[:3, :3].T + c0[:3, 3]
            s = 1.0 / float(pts0.norm(dim=-1).mean().clamp_min(1e-12))
            T = torch.diag(torch.tensor([s, s, s, 1.0])) @ c0
        src = cls(imgs, cameras, depth, valid.float(), torch.zeros(0), T, "oracle")
        cams = src.to_canonical(cameras)
        depth = depth * src.scale
        return cls(imgs, cams, depth, valid.float(), unproject(depth, cams), T, "oracle")

    @classmethod
    def from_vggt(cls, outputs: dict, images, batch_index: int = 0) -> "GeometrySource":
        """VGGT outputs (pose_enc [B, S, 9], depth [B, S, H, W, 1], depth_conf [B, S, H, W], optional world_points
        [B, S, H, W, 3]) and the input images [B, S, 3, H, W] or [S, 3, H, W] in [0, 1]."""
        for key in ("pose_enc", "depth", "depth_conf"):
            if key not in outputs:
                raise GeometryError(f"outputs: missing {key!r}; run VGGT with its camera and depth heads enabled")
        pose = _tensor(outputs["pose_enc"], "outputs['pose_enc']")
        _check(pose, "outputs['pose_enc']", (None, None, 9), "pass the model's [B, S, 9] pose encoding")
        B, S = pose.shape[:2]
        if not 0 <= batch_index < B:
            raise GeometryError(f"batch_index: {batch_index} outside the batch of {B}; pick 0..{B - 1}")
        depth = _tensor(outputs["depth"], "outputs['depth']")
        _check(depth, "outputs['depth']", (B, S, None, None, 1), "pass the model's [B, S, H, W, 1] depth")
        depth = depth[batch_index, ..., 0]
        H, W = depth.shape[1:]
        conf = _tensor(outputs["depth_conf"], "outputs['depth_conf']")
        _check(conf, "outputs['depth_conf']", (B, S, H, W), "pass the model's [B, S, H, W] depth_conf")
        imgs = _tensor(images, "images")
        if imgs.dim() == 4:
            imgs = imgs[None]
        _check(imgs, "images", (B, S, 3, H, W), "pass the images given to the model, [B, S, 3, H, W] in [0, 1]")
        extri, K = decode_pose_encoding(pose[batch_index], H, W)
        cam_from_world = torch.cat([_orthonormalise(extri[:, :, :3]), extri[:, :, 3:]], -1)
        cams = Camera(K, cam_from_world, W, H)
        valid = torch.isfinite(depth) & (depth > 0)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        if "world_points" in outputs and outputs["world_points"] is not None:
            pts = _tensor(outputs["world_points"], "outputs['world_points']")
            _check(pts, "outputs['world_points']", (B, S, H, W, 3), "pass the model's [B, S, H, W, 3] points")
            pts = pts[batch_index]
        else:
            pts = unproject(depth, cams)
        c = torch.where(valid, torch.nan_to_num(conf[batch_index]), torch.zeros_like(depth))
        return cls(imgs[batch_index].permute(0, 2, 3, 1).contiguous(), cams, depth, c, pts, torch.eye(4), "vggt")

    def with_cameras(self, K: torch.Tensor, cam_from_world: torch.Tensor) -> tuple["GeometrySource", float]:
        """This geometry put into known cameras: K [S, 3, 3] (of these images, as preprocessed) and cam_from_world
        [S, 3, 4] in any world frame and scale. Returns (source, scale): the world becomes the first given camera
        and lengths are multiplied by `scale`, chosen so that the given camera centres spread as the predicted
        ones do (root-mean-square distance from the first camera; rotation-free, so a wrongly rotated prediction
        still fixes the scale). The predicted depth maps keep their values (z is a distance along each camera's
        own axis: only the scale of the frame matters) and so stay at VGGT's scale; cameras, points and the
        exports follow the given cameras. With one view, or given cameras that do not move, the scale is 1.
        `canonical_from_world` takes the given world into the returned frame (for exports back to it)."""
        S = len(self)
        K, E = _tensor(K, "K"), _tensor(cam_from_world, "cam_from_world")
        _check(K, "K", (S, 3, 3), f"pass one 3x3 intrinsic matrix per source view ({S})")
        _check(E, "cam_from_world", (S, 3, 4), f"pass one [R | t] per source view ({S})")
        E4 = torch.eye(4, dtype=torch.float64).repeat(S, 1, 1)
        E4[:, :3] = E.double()
        rel = E4 @ torch.linalg.inv(E4[0])                              # cam_i_from_cam_0
        c_given = -(rel[:, :3, :3].transpose(1, 2) @ rel[:, :3, 3:])[..., 0]
        c_pred = self.cameras.centers.detach().double()
        if c_pred.dim() == 1:
            c_pred = c_pred[None]
        spread_g = float(c_given.norm(dim=-1).pow(2).mean().sqrt())
        spread_p = float(c_pred.norm(dim=-1).pow(2).mean().sqrt())
        scale = spread_p / spread_g if S > 1 and spread_g > 1e-12 and spread_p > 1e-12 else 1.0
        rel[:, :3, 3] *= scale
        cams = Camera(K.float(), rel[:, :3].float(), self.cameras.width, self.cameras.height)
        T = torch.diag(torch.tensor([scale, scale, scale, 1.0], dtype=torch.float64)) @ E4[0]
        src = GeometrySource(self.images, cams, self.depth, self.confidence, unproject(self.depth, cams),
                             T.float(), self.kind)
        return src, scale

    def trust_warnings(self) -> list[str]:
        """Signs that this geometry cannot be trusted, one sentence each (empty when none is found): a depth
        confidence nearly constant over every image (a head that learned nothing per pixel), cameras collapsed
        onto one pose, depth with no structure (nearly constant in every view). Cheap; for the CLI's warnings."""
        out = []
        S = len(self)
        valid = self.valid
        if self.kind == "vggt" and valid.any():
            c = torch.stack([self.confidence[i][valid[i]].float().std() / self.confidence[i][valid[i]].float().mean()
                             .clamp_min(1e-12) if valid[i].any() else torch.tensor(0.0) for i in range(S)])
            if float(c.max()) < 0.02:
                out.append(f"the depth confidence is nearly constant over every image (relative spread "
                           f"{float(c.max()):.3f}): the confidence head carries no per-pixel information")
        d = torch.stack([self.depth[i][valid[i]].float().std() / self.depth[i][valid[i]].float().mean().clamp_min(1e-12)
                         if valid[i].sum() > 1 else torch.tensor(0.0) for i in range(S)])
        if float(d.max()) < 0.01:
            out.append(f"the depth has no structure (relative spread under 1 % in every view, at most "
                       f"{float(d.max()):.4f}): the depth head sees no scene")
        if S > 1:
            R = self.cameras.cam_from_world[:, :, :3].double()
            angle = rotation_angle_deg(R[:1], R[1:])                   # each view against the first
            c = self.cameras.centers.double()
            z = self.depth[valid].double().median() if valid.any() else torch.tensor(1.0, dtype=torch.float64)
            spread = float((c - c.mean(0)).norm(dim=-1).max() / z.clamp_min(1e-12))
            if float(angle.max()) < 1.0 and spread < 0.01:
                out.append(f"the cameras have collapsed onto one pose (all within {float(angle.max()):.2f} deg and "
                           f"{spread:.3f} of the scene depth): the camera head does not tell the views apart")
            elif S > 2:  # the first camera apart, every other one on one pose: a head that learned a mean pose
                Ro = R[1:]
                i, j = torch.combinations(torch.arange(S - 1), 2).unbind(-1)
                among = rotation_angle_deg(Ro[i], Ro[j])
                co = c[1:]
                spread_o = float((co - co.mean(0)).norm(dim=-1).max() / z.clamp_min(1e-12))
                if float(among.max()) < 3.0 and spread_o < 0.05 and float(angle.min()) > 10.0:
                    out.append(f"the cameras have collapsed: all {S - 1} views after the first share one pose (within "
                               f"{float(among.max()):.1f} deg), {float(angle.min()):.0f} deg from the first; the camera "
                               "head does not tell the views apart")
        return out

    def to_canonical(self, cameras: Camera) -> Camera:
        """Cameras of the input world frame → the same cameras in this source's frame."""
        T = self.canonical_from_world.double()
        s = self.scale
        R, t = cameras.cam_from_world.detach().double()[:, :, :3], cameras.cam_from_world.detach().double()[:, :, 3:]
        # x_c = s Q x_w + b, so s x_cam = s (R x_w + t) = R Q^T x_c + (s t - R Q^T b)
        Q, b = T[:3, :3] / s, T[:3, 3:]
        R2 = R @ Q.T
        t2 = s * t - R2 @ b
        E = torch.cat([R2, t2], -1).float()
        return Camera(cameras.K.detach(), E if cameras.batched else E[0], cameras.width, cameras.height)

    def __len__(self) -> int:
        return self.depth.shape[0]


# ----------------------------------------------------------------------------- depth → mesh

@dataclass(frozen=True)
class GridSettings:
    """When a pixel-grid triangle is kept. A triangle bridging a depth discontinuity fails at least one test.

    max_depth_ratio: zmax / zmin - 1 over its three vertices.
    max_edge_px: longest edge divided by the pixel footprint zmin / f (about 1.4 for a fronto-parallel quad).
    max_angle_deg: angle between the viewing ray and the triangle's normal.
    conf_quantile: drop pixels below this quantile of the view's valid confidences (0 keeps all).
    min_confidence: and below this absolute confidence (VGGT's depth_conf is >= 1).
    """

    max_depth_ratio: float = 0.05
    max_edge_px: float = 12.0
    max_angle_deg: float = 86.0
    conf_quantile: float = 0.1
    min_confidence: float = 0.0


def keep_mask(depth: torch.Tensor, confidence: torch.Tensor | None, settings: GridSettings) -> torch.Tensor:
    """depth [S, H, W], confidence [S, H, W] → bool [S, H, W]: valid pixels that pass the confidence filter."""
    keep = torch.isfinite(depth) & (depth > 0)
    if confidence is None:
        return keep
    conf = torch.nan_to_num(confidence, nan=0.0)
    for s in range(depth.shape[0]):
        c = conf[s][keep[s]]
        if c.numel() == 0:
            continue
        thr = settings.min_confidence
        if settings.conf_quantile > 0:
            thr = max(thr, float(torch.quantile(c.float()[:: max(1, c.numel() // 200_000)], settings.conf_quantile)))
        keep[s] &= conf[s] >= thr
    return keep


def _view_triangles(P: torch.Tensor, z: torch.Tensor, keep: torch.Tensor, center: torch.Tensor, f: float,
                    st: GridSettings) -> torch.Tensor:
    """One view: world points P [H, W, 3], z [H, W], keep [H, W] → kept faces [F, 3] into the flattened grid."""
    H, W = z.shape
    idx = torch.arange(H * W).reshape(H, W)
    i00, i01, i10, i11 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    zf = z.reshape(-1)
    diag_a = (zf[i00] - zf[i11]).abs() <= (zf[i01] - zf[i10]).abs()  # split along the flatter diagonal
    t1 = torch.where(diag_a[..., None], torch.stack([i00, i10, i11], -1), torch.stack([i00, i10, i01], -1))
    t2 = torch.where(diag_a[..., None], torch.stack([i00, i11, i01], -1), torch.stack([i01, i10, i11], -1))
    tri = torch.cat([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    kf = keep.reshape(-1)
    tri = tri[kf[tri].all(1)]
    if tri.numel() == 0:
        return tri
    zt = zf[tri]
    zmin, zmax = zt.amin(1), zt.amax(1)
    ok = zmax <= zmin * (1 + st.max_depth_ratio)
    Pf = P.reshape(-1, 3)
    v0, v1, v2 = Pf[tri[:, 0]], Pf[tri[:, 1]], Pf[tri[:, 2]]
    edge = torch.stack([(v1 - v0).norm(dim=1), (v2 - v1).norm(dim=1), (v0 - v2).norm(dim=1)], 1).amax(1)
    ok &= edge * f <= st.max_edge_px * zmin
    n = torch.cross(v1 - v0, v2 - v0, dim=1)
    ray = (v0 + v1 + v2) / 3 - center
    cos = -(n * ray).sum(1) / (n.norm(dim=1) * ray.norm(dim=1)).clamp_min(1e-20)
    ok &= cos >= math.cos(math.radians(st.max_angle_deg))
    return tri[ok]


def mesh_from_depth(depth, cameras: Camera, confidence=None, images=None, *, settings: GridSettings | None = None,
                    name: str = "depth_mesh") -> Mesh:
    """Grid-triangulate each view's depth and join the views into one mesh (views are not stitched).

    depth: [S, H, W] z-depth, 0 = invalid; cameras: S cameras of W x H; confidence: [S, H, W] or None;
    images: [S, H, W, 3] sRGB in [0, 1] or None (vertex colours). Returns a Mesh with unlit material, faces
    facing their camera, and vertex_colors when images are given. Raises GeometryError when nothing survives.
    """
    return mesh_from_depth_with_pixels(depth, cameras, confidence, images, settings=settings, name=name)[0]


def mesh_from_depth_with_pixels(depth, cameras: Camera, confidence=None, images=None, *,
                                settings: GridSettings | None = None,
                                name: str = "depth_mesh") -> tuple[Mesh, torch.Tensor]:
    """mesh_from_depth, and each vertex's pixel: pixels [V] int64 indices into the flattened [S, H, W] maps
    (so any per-pixel map m gives per-vertex values m.reshape(-1)[pixels], as the vertex colours are taken)."""
    st = settings or GridSettings()
    d = _tensor(depth, "depth")
    if d.dim() == 2:
        d = d[None]
    _check(d, "depth", (None, None, None), "pass z-depth maps [S, H, W]")
    S, H, W = d.shape
    _check_cameras(cameras, S, H, W)
    conf = None
    if confidence is not None:
        conf = _tensor(confidence, "confidence")
        conf = conf[None] if conf.dim() == 2 else conf
        _check(conf, "confidence", (S, H, W), "pass one confidence map per depth map")
    imgs = None
    if images is not None:
        imgs = _tensor(images, "images")
        imgs = imgs[None] if imgs.dim() == 3 else imgs
        _check(imgs, "images", (S, H, W, 3), "pass sRGB images [S, H, W, 3] in [0, 1]")
    if H < 2 or W < 2:
        raise GeometryError(f"depth: {W}x{H} maps are too small to triangulate; pass maps of at least 2x2 pixels")
    n_valid = int((torch.isfinite(d) & (d > 0)).sum())
    if n_valid == 0:
        raise GeometryError(f"depth: all {S}x{H}x{W} pixels are 0 or invalid; nothing to triangulate — "
                            "check that the depth maps come from the views and are z-depth, not disparity")
    d = torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    keep = keep_mask(d, conf, st)
    if not keep.any():
        raise GeometryError(f"confidence: none of the {n_valid} valid depth pixels reaches the confidence threshold "
                            f"(min_confidence={st.min_confidence}, conf_quantile={st.conf_quantile}); "
                            "lower min_confidence or check the confidence maps")
    P = unproject(d, cameras)
    centers = cameras.centers.detach().float()
    f = ((cameras.K[:, 0, 0] + cameras.K[:, 1, 1]) / 2).detach().float()
    verts, faces, cols, pixels = [], [], [], []
    base = 0
    for s in range(S):
        tri = _view_triangles(P[s], d[s], keep[s], centers[s], float(f[s]), st)
        if tri.numel() == 0:
            continue
        used, inv = torch.unique(tri.reshape(-1), return_inverse=True)
        verts.append(P[s].reshape(-1, 3)[used])
        faces.append(inv.reshape(-1, 3) + base)
        pixels.append(used + s * H * W)
        if imgs is not None:
            cols.append(imgs[s].reshape(-1, 3)[used].clamp(0, 1))
        base += used.numel()
    if not faces:
        raise GeometryError(f"depth: {int(keep.sum())} pixels pass the filters but no triangle passes the "
                            f"discontinuity tests ({st}); the depth is too noisy or sparse — raise max_depth_ratio")
    mesh = Mesh(torch.cat(verts), torch.cat(faces), vertex_colors=torch.cat(cols) if cols else None,
                material=Material.unlit(), name=name)
    return mesh, torch.cat(pixels)


# ----------------------------------------------------------------------------- fusion

@dataclass(frozen=True)
class FuseSettings:
    """Screened Poisson fusion through pymeshlab, then cleaning and quadric decimation.

    poisson_depth: octree depth (8 ≈ 256³ cells over the bounding box). threads: pymeshlab's Poisson threads;
    1 is the fast setting on shared CPUs: measured here (2 cores shared), depth 8 on 300k points took 5.7 s with
    1 thread and 38 s with 2; depth 9 on 8 views of 518² took 85 s and 228 s (`distill bench bake
    --poisson-threads 1,2`).
    trim: drop output faces farther than `trim` x the median point spacing from every input point (Poisson
    closes holes with surfaces nobody saw). min_component_faces: drop smaller connected components.
    face_budget: decimate to at most this many faces. max_points: random subset of points fed to Poisson.
    method: 'poisson' (screened Poisson on oriented points) or 'tsdf' (VCG's volumetric merge of the per-view
    grid meshes, Curless-Levoy signed distances; keeps holes open, no trimming needed) with voxels of
    `tsdf_voxel_percent` percent of the bounding-box diagonal.
    """

    method: str = "poisson"
    tsdf_voxel_percent: float = 0.5
    poisson_depth: int = 8
    threads: int = 1
    trim: float = 4.0
    min_component_faces: int = 50
    face_budget: int = 50_000
    max_points: int = 300_000
    seed: int = 0


def fuse_depth(depth, cameras: Camera, confidence=None, images=None, *, grid: GridSettings | None = None,
               settings: FuseSettings | None = None, name: str = "fused_mesh") -> Mesh:
    """Fuse S depth maps into one mesh (screened Poisson or TSDF, see FuseSettings), cleaned and decimated.

    depth [S, H, W], cameras S x (W x H), confidence [S, H, W] or None, images [S, H, W, 3] or None.
    Oriented points come from the per-view grid meshes (so discontinuities never give points normals).
    Returns a Mesh with vertex colours from the nearest input point when images are given.
    """
    import pymeshlab as ml
    from scipy.spatial import cKDTree

    st = settings or FuseSettings()
    if st.method not in ("poisson", "tsdf"):
        raise GeometryError(f"FuseSettings.method: unknown {st.method!r}; use 'poisson' or 'tsdf'")
    views = mesh_from_depth(depth, cameras, confidence, images, settings=grid, name=name)
    if st.method == "tsdf":
        return _fuse_tsdf(depth, cameras, confidence, images, grid, views, st, name)
    pts = views.vertices.numpy().astype(np.float64)
    nrm = views.vertex_normals().numpy().astype(np.float64)
    cols = views.vertex_colors.numpy() if views.vertex_colors is not None else None
    if pts.shape[0] > st.max_points:
        sel = np.random.default_rng(st.seed).choice(pts.shape[0], st.max_points, replace=False)
        pts, nrm = pts[sel], nrm[sel]
        cols = cols[sel] if cols is not None else None
    if pts.shape[0] < 100:
        raise GeometryError(f"depth: only {pts.shape[0]} oriented points survive the filters; Poisson needs "
                            "hundreds — pass denser depth or loosen the GridSettings")
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=pts, v_normals_matrix=nrm))
    ms.generate_surface_reconstruction_screened_poisson(depth=st.poisson_depth, threads=st.threads,
                                                        preclean=False)
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix()
    tree = cKDTree(pts)
    spacing = float(np.median(tree.query(pts[:: max(1, len(pts) // 5000)], k=2)[0][:, 1]))
    dist = tree.query(V, k=1)[0]
    far = dist > st.trim * max(spacing, 1e-12) + 2.0 * _cell(pts, st.poisson_depth)
    F = F[~far[F].any(1)]
    if F.shape[0] == 0:
        raise GeometryError("depth: Poisson produced no surface near the input points; "
                            "raise FuseSettings.poisson_depth or check the normals' orientation")
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    V, F = _clean_and_decimate(ms, st.min_component_faces, st.face_budget)
    vc = None
    if cols is not None:
        vc = torch.from_numpy(cols[tree.query(V, k=1)[1]]).float()
    return Mesh(torch.from_numpy(V).float(), torch.from_numpy(F).long(), vertex_colors=vc,
                material=Material.unlit(), name=name)


def _fuse_tsdf(depth, cameras, confidence, images, grid, views: Mesh, st: FuseSettings, name: str) -> Mesh:
    """VCG volumetric merge (pymeshlab generate_surface_reconstruction_vcg) of the views' grid meshes, one
    range map (layer) per view."""
    import pymeshlab as ml
    from scipy.spatial import cKDTree

    d = _tensor(depth, "depth")
    d = d[None] if d.dim() == 2 else d
    ms = ml.MeshSet()
    for s in range(d.shape[0]):
        pick = (lambda x: None if x is None else _tensor(x, "view")[s:s + 1])
        try:
            m = mesh_from_depth(d[s:s + 1], cameras[s], pick(confidence), pick(images), settings=grid)
        except GeometryError:
            continue  # a view with nothing left; the others still merge
        ms.add_mesh(ml.Mesh(vertex_matrix=m.vertices.numpy().astype(np.float64),
                            face_matrix=m.faces.numpy().astype(np.int32)))
    with _quiet_output():  # the VCG filter prints its progress from C++
        ms.generate_surface_reconstruction_vcg(voxsize=ml.PercentageValue(st.tsdf_voxel_percent), geodesic=2.0,
                                               openresult=True, smoothnum=1, mergecolor=False)
    if ms.current_mesh().face_number() == 0:
        raise GeometryError("depth: the TSDF merge produced no surface; lower FuseSettings.tsdf_voxel_percent "
                            "or use method='poisson'")
    V, F = _clean_and_decimate(ms, st.min_component_faces, st.face_budget)
    vc = None
    if views.vertex_colors is not None:
        vc = views.vertex_colors[torch.from_numpy(cKDTree(views.vertices.numpy()).query(V, k=1)[1])]
    return Mesh(torch.from_numpy(V).float(), torch.from_numpy(F).long(), vertex_colors=vc,
                material=Material.unlit(), name=name)


class _quiet_output:
    """Send file descriptors 1 and 2 to /dev/null for the block (C++ progress output), restoring them after."""

    def __enter__(self):
        import ctypes
        import os
        import sys
        sys.stdout.flush()
        sys.stderr.flush()
        self._libc = ctypes.CDLL(None)
        self._saved = [os.dup(1), os.dup(2)]
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)
        os.dup2(self._null, 2)

    def __exit__(self, *exc):
        import os
        self._libc.fflush(None)  # C stdio buffers still pointing at /dev/null
        for fd, saved in zip((1, 2), self._saved):
            os.dup2(saved, fd)
            os.close(saved)
        os.close(self._null)
        return False


def _cell(pts: np.ndarray, depth: int) -> float:
    return float((pts.max(0) - pts.min(0)).max()) * 1.1 / (2 ** depth)


def _clean_and_decimate(ms, min_component_faces: int, face_budget: int) -> tuple[np.ndarray, np.ndarray]:
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=min_component_faces)
    if ms.current_mesh().face_number() > face_budget:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(face_budget), preservenormal=True,
                                                    qualitythr=0.3, optimalplacement=True, autoclean=True)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float32), m.face_matrix().astype(np.int64)


def decimate(mesh: Mesh, face_budget: int, *, min_component_faces: int = 0) -> Mesh:
    """Clean (duplicates, non-manifold edges, small components) and quadric-decimate to <= face_budget faces.

    Vertex colours, if any, are carried by nearest original vertex; uv and texture are dropped (bake after this).
    """
    import pymeshlab as ml
    from scipy.spatial import cKDTree

    if face_budget < 4:
        raise GeometryError(f"face_budget: {face_budget} is too small; pass at least 4 faces")
    if mesh.num_faces == 0:
        raise GeometryError(f"{mesh.name}: the mesh has no faces; nothing to decimate")
    V0 = mesh.vertices.detach().numpy().astype(np.float64)
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=V0, face_matrix=mesh.faces.numpy().astype(np.int32)))
    V, F = _clean_and_decimate(ms, min_component_faces, face_budget)
    vc = None
    if mesh.vertex_colors is not None:
        vc = mesh.vertex_colors.detach()[torch.from_numpy(cKDTree(V0).query(V, k=1)[1])]
    return Mesh(torch.from_numpy(V), torch.from_numpy(F), vertex_colors=vc, material=mesh.material, name=mesh.name)
