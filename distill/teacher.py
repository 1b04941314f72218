"""Teacher renders: what the reconstructed, textured geometry says a target camera sees, and where to trust it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from renderers import Camera, Material, Mesh, Scene

from .bake import BakeResult
from .errors import DistillError


class TeacherError(DistillError):
    """Inputs a teacher render cannot use (no mesh, no camera, wrong types)."""


@dataclass(frozen=True)
class TeacherSettings:
    """erode_px: invalidate pixels within this many pixels of a silhouette or a depth edge.
    depth_edge_ratio: neighbouring depths differing by more than this fraction of the nearer one form an edge.
    min_confidence: invalidate pixels whose baked confidence (when given) is below this; unseen texels are 0."""

    erode_px: int = 2
    depth_edge_ratio: float = 0.03
    min_confidence: float = 1e-3


@dataclass(frozen=True)
class TeacherRender:
    """rgb [N, H, W, 3] sRGB; depth [N, H, W] z (0 = no hit); hit [N, H, W] bool; valid [N, H, W] bool (hit, away
    from silhouettes and depth edges, confident); confidence [N, H, W] rendered baked confidence (1 without one).
    No leading N for a single (unbatched) camera. Not differentiable (GLRenderer)."""

    rgb: torch.Tensor
    depth: torch.Tensor
    hit: torch.Tensor
    valid: torch.Tensor
    confidence: torch.Tensor


def _dilate(mask: torch.Tensor, r: int) -> torch.Tensor:  # [N, H, W] bool
    if r <= 0:
        return mask
    return F.max_pool2d(mask.float()[:, None], 2 * r + 1, stride=1, padding=r)[:, 0] > 0


def depth_edges(depth: torch.Tensor, ratio: float) -> torch.Tensor:
    """depth [N, H, W] → bool [N, H, W]: pixels next to a neighbour (4-connected) whose depth jumps by > ratio,
    or next to a miss."""
    hit = depth > 0
    edge = torch.zeros_like(hit)
    for a, b, ea, eb in ((depth[:, :-1], depth[:, 1:], edge[:, :-1], edge[:, 1:]),
                         (depth[:, :, :-1], depth[:, :, 1:], edge[:, :, :-1], edge[:, :, 1:])):
        jump = (a - b).abs() > ratio * torch.minimum(a, b).clamp_min(1e-12)
        e = ((a > 0) != (b > 0)) | ((a > 0) & (b > 0) & jump)
        ea |= e  # views into `edge`: mark both pixels of the pair
        eb |= e
    return edge & hit


def teacher_render(meshes: Mesh | BakeResult | Sequence[Mesh], cameras: Camera,
                   settings: TeacherSettings | None = None) -> TeacherRender:
    """Render textured meshes (a BakeResult carries its confidence texture) at target cameras with GLRenderer.

    meshes: a Mesh, a list of Meshes (e.g. per-view meshes) or a BakeResult; cameras: N target cameras.
    """
    from renderers import GLRenderer

    st = settings or TeacherSettings()
    conf_tex = None
    if isinstance(meshes, BakeResult):
        conf_tex, meshes = meshes.confidence, [meshes.mesh]
    elif isinstance(meshes, Mesh):
        meshes = [meshes]
    meshes = list(meshes)
    if not meshes or not all(isinstance(m, Mesh) for m in meshes):
        raise TeacherError("meshes: expected a Mesh, a BakeResult or a non-empty list of Meshes")
    if not isinstance(cameras, Camera):
        raise TeacherError(f"cameras: expected renderers.Camera, got {type(cameras).__name__}")
    gl = GLRenderer()
    res = gl.render(Scene(meshes=meshes), cameras)
    N, H, W = len(cameras), cameras.height, cameras.width
    rgb, depth, hit = res.rgb.reshape(N, H, W, 3), res.depth.reshape(N, H, W), res.mask.reshape(N, H, W)
    conf = torch.ones(N, H, W)
    if conf_tex is not None:
        m = meshes[0]
        cm = Mesh(m.vertices, m.faces, uv=m.uv, texture=conf_tex[..., None].expand(-1, -1, 3).contiguous(),
                  material=Material.unlit(), name=f"{m.name}.confidence")
        conf = gl.render(Scene(meshes=[cm]), cameras).rgb.reshape(N, H, W, 3)[..., 0]
    r = st.erode_px
    valid = hit & ~_dilate(~hit, r) & ~_dilate(depth_edges(depth, st.depth_edge_ratio), r)
    if conf_tex is not None:
        valid &= conf >= st.min_confidence
    conf = torch.where(hit, conf, torch.zeros(()))
    out = TeacherRender(rgb, depth, hit, valid, conf)
    if not cameras.batched:
        out = TeacherRender(*(t[0] for t in (out.rgb, out.depth, out.hit, out.valid, out.confidence)))
    return out


class ReprojectionTeacher:
    """`teacher(batch, out)` for distill.train: per sample, per-view meshes from depth (vertex colours from the
    source images, no bake: fast enough per step) rendered at the batch's target cameras.

    geometry: 'predicted' uses the model's depth, depth_conf and decoded pose_enc (what VGGT's geometry says);
    'oracle' uses the batch's depth and cameras (an upper bound, for tests and ablations).
    Returns {"rgb": [B, T, 3, H, W], "valid": [B, T, H, W] bool, "depth": [B, T, H, W]} on the batch's device;
    a sample whose depth yields no mesh gets valid = False everywhere instead of stopping training.
    """

    def __init__(self, geometry: str = "predicted", grid=None, settings: TeacherSettings | None = None):
        if geometry not in ("predicted", "oracle"):
            raise TeacherError(f"geometry: expected 'predicted' or 'oracle', got {geometry!r}")
        self.geometry, self.grid, self.settings = geometry, grid, settings

    def __call__(self, batch: dict, out: dict) -> dict:
        from .geometry import GeometryError, GeometrySource, mesh_from_depth

        images = batch["images"]                                    # [B, S, 3, H, W]
        B, S, _, H, W = images.shape
        tK, tE = batch["target_K"], batch["target_cam_from_world"]  # [B, T, 3, 3], [B, T, 3, 4]
        T, h, w = tK.shape[1], batch["target_images"].shape[-2], batch["target_images"].shape[-1]
        rgb, valid, depth = torch.zeros(B, T, h, w, 3), torch.zeros(B, T, h, w, dtype=torch.bool), torch.zeros(B, T, h, w)
        for b in range(B):
            imgs = images[b].detach().float().cpu().permute(0, 2, 3, 1)
            if self.geometry == "predicted":
                src = GeometrySource.from_vggt({k: out[k] for k in ("pose_enc", "depth", "depth_conf")},
                                               images.detach().cpu(), batch_index=b)
                d, cams, conf = src.depth, src.cameras, src.confidence
            else:
                d, conf = batch["depth"][b].detach().float().cpu(), None
                cams = Camera(batch["K"][b].detach().float().cpu(), batch["cam_from_world"][b].detach().float().cpu(),
                              W, H)
            try:
                mesh = mesh_from_depth(d, cams, conf, imgs, settings=self.grid)
            except GeometryError:
                continue
            target = Camera(tK[b].detach().float().cpu(), tE[b].detach().float().cpu(), w, h)
            r = teacher_render(mesh, target, self.settings)
            rgb[b], valid[b], depth[b] = (r.rgb, r.valid, r.depth) if target.batched else \
                (r.rgb[None], r.valid[None], r.depth[None])
        dev = images.device
        return {"rgb": rgb.permute(0, 1, 4, 2, 3).contiguous().to(dev), "valid": valid.to(dev), "depth": depth.to(dev)}
