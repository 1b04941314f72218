"""Teacher renders: what the reconstructed, textured geometry says a target camera sees, and where to trust it."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from renderers import Camera, Mesh, Scene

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


def _render(meshes: list[Mesh], cameras: Camera, st: TeacherSettings, confidence: torch.Tensor | None = None):
    """One GLRenderer pass (no normals) of `meshes` at N cameras: rgb [N, H, W, 3], depth, hit, valid (hit away
    from silhouettes and depth edges) [N, H, W], and `confidence` (the first mesh's: [V] per vertex or an [h, w]
    texture) rendered in the same pass as an extra channel, [N, H, W], or None."""
    from renderers import GLRenderer

    channel = None if confidence is None else [confidence] + [None] * (len(meshes) - 1)
    res = GLRenderer().render(Scene(meshes=meshes), cameras, normals=False, channel=channel)
    N, H, W = len(cameras), cameras.height, cameras.width
    rgb, depth, hit = res.rgb.reshape(N, H, W, 3), res.depth.reshape(N, H, W), res.mask.reshape(N, H, W)
    r = st.erode_px
    valid = hit & ~_dilate(~hit, r) & ~_dilate(depth_edges(depth, st.depth_edge_ratio), r)
    return rgb, depth, hit, valid, None if confidence is None else res.channel.reshape(N, H, W)


def teacher_render(meshes: Mesh | BakeResult | Sequence[Mesh], cameras: Camera,
                   settings: TeacherSettings | None = None) -> TeacherRender:
    """Render textured meshes (a BakeResult carries its confidence texture) at target cameras with GLRenderer.

    meshes: a Mesh, a list of Meshes (e.g. per-view meshes) or a BakeResult; cameras: N target cameras.
    One pass: the confidence comes out of the same render as an extra channel (blended as the texture is).
    """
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
    if conf_tex is not None and meshes[0].uv is None:
        raise TeacherError(f"meshes: the BakeResult's mesh {meshes[0].name} has no uv for its confidence texture")
    rgb, depth, hit, valid, conf = _render(meshes, cameras, st, conf_tex)
    if conf is None:
        conf = torch.ones(hit.shape)
    else:
        valid &= conf >= st.min_confidence
    conf = torch.where(hit, conf, torch.zeros(()))
    out = TeacherRender(rgb, depth, hit, valid, conf)
    if not cameras.batched:
        out = TeacherRender(*(t[0] for t in (out.rgb, out.depth, out.hit, out.valid, out.confidence)))
    return out


@dataclass(frozen=True)
class Reprojection:
    """The geometry rendered into a batch of target cameras: rgb [B, T, 3, H, W] sRGB (channels first, as model
    tensors); depth [B, T, H, W] z in the geometry's frame and scale (0 = no hit); hit, valid [B, T, H, W] bool
    (valid: hit, away from silhouettes and depth edges, confident); confidence [B, T, H, W] in [0, 1]
    (1 - 1 / VGGT's depth_conf rendered from the sources, 1 for given geometry without one; 0 off the hit)."""

    rgb: torch.Tensor
    depth: torch.Tensor
    hit: torch.Tensor
    valid: torch.Tensor
    confidence: torch.Tensor

    def model_input(self) -> dict:
        """What `model.nvs.VGGTNVS(target_reprojection=...)` reads (a plain dict: `model` imports no distill)."""
        return {"rgb": self.rgb, "depth": self.depth, "valid": self.valid, "confidence": self.confidence}

    def to(self, device) -> "Reprojection":
        """The same tensors on `device`."""
        return Reprojection(*(t.to(device) for t in (self.rgb, self.depth, self.hit, self.valid, self.confidence)))


def _cpu(x: torch.Tensor, name: str) -> torch.Tensor:
    """A detached float32 CPU copy of a tensor input (GLRenderer's side)."""
    if not isinstance(x, torch.Tensor):
        raise TeacherError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x.detach().float().cpu()


@torch.no_grad()
def reproject(images: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
              target_K: torch.Tensor, target_cam_from_world: torch.Tensor, confidence: torch.Tensor | None = None,
              *, meshes: Sequence[Mesh | BakeResult | None] | None = None, size: tuple[int, int] | None = None,
              grid=None, settings: TeacherSettings | None = None) -> Reprojection:
    """Render the geometry of each sample into its target cameras with GLRenderer (no gradients).

    images [B, S, 3, H, W] in [0, 1]; depth [B, S, H, W] z (0 = unknown); K [B, S, 3, 3], cam_from_world
    [B, S, 3, 4] (one frame per sample, e.g. the first source camera's at VGGT's scale); target_K [B, T, 3, 3],
    target_cam_from_world [B, T, 3, 4] in that frame; confidence [B, S, H, W] (VGGT's depth_conf, >= 1) or None.
    Each sample's depth maps become per-view meshes (`distill.geometry.mesh_from_depth`, which breaks them at
    depth edges, coloured by the source pixels); `meshes[b]` (a baked Mesh or BakeResult, e.g. from reconstruct)
    replaces sample b's depth meshes where given. size: the target images' (H, W) (default the sources').
    A sample whose depth yields no mesh renders as nothing (valid False), so a training step never stops on it.
    """
    from .geometry import GeometryError, mesh_from_depth_with_pixels

    if images.dim() != 5 or images.shape[2] != 3:
        raise TeacherError(f"images: expected [B, S, 3, H, W], got {list(images.shape)}")
    B, S, _, H, W = images.shape
    for name, x, shape in (("depth", depth, (B, S, H, W)), ("K", K, (B, S, 3, 3)),
                           ("cam_from_world", cam_from_world, (B, S, 3, 4))):
        if tuple(x.shape) != shape:
            raise TeacherError(f"{name}: expected {list(shape)}, got {list(x.shape)}")
    if target_K.dim() != 4 or target_K.shape[0] != B or tuple(target_K.shape[2:]) != (3, 3) or \
            tuple(target_cam_from_world.shape) != (B, target_K.shape[1], 3, 4):
        raise TeacherError(f"target_K [B={B}, T, 3, 3] and target_cam_from_world [B={B}, T, 3, 4] expected, got "
                           f"{list(target_K.shape)} and {list(target_cam_from_world.shape)}")
    if confidence is not None and tuple(confidence.shape) != (B, S, H, W):
        raise TeacherError(f"confidence: expected {[B, S, H, W]}, got {list(confidence.shape)}")
    if meshes is not None and len(meshes) != B:
        raise TeacherError(f"meshes: expected one entry (or None) per sample, {B}, got {len(meshes)}")
    T = target_K.shape[1]
    h, w = size or (H, W)
    rgb, d_out = torch.zeros(B, T, h, w, 3), torch.zeros(B, T, h, w)
    hit, valid = torch.zeros(B, T, h, w, dtype=torch.bool), torch.zeros(B, T, h, w, dtype=torch.bool)
    conf_out = torch.zeros(B, T, h, w)
    imgs_all = _cpu(images, "images").permute(0, 1, 3, 4, 2)
    depth, K, E = (_cpu(x, n) for x, n in ((depth, "depth"), (K, "K"), (cam_from_world, "cam_from_world")))
    tK, tE = _cpu(target_K, "target_K"), _cpu(target_cam_from_world, "target_cam_from_world")
    conf = None if confidence is None else _cpu(confidence, "confidence")
    for b in range(B):
        target = Camera(tK[b], tE[b], w, h)
        given = None if meshes is None else meshes[b]
        if given is not None:
            r = teacher_render(given, target, settings)
            c = r.confidence
        else:
            cams = Camera(K[b], E[b], W, H)
            cb = None if conf is None else conf[b]
            try:
                mesh, pixels = mesh_from_depth_with_pixels(depth[b], cams, cb, imgs_all[b], settings=grid)
            except GeometryError:
                continue
            # the confidence as a per-vertex channel of the same mesh, blended as its colours, in the same pass
            level = None if cb is None else (1.0 - 1.0 / cb.clamp_min(1.0)).reshape(-1)[pixels]
            out_rgb, out_d, out_hit, out_valid, c = _render([mesh], target, settings or TeacherSettings(), level)
            c = out_hit.float() if c is None else torch.where(out_hit, c, torch.zeros(()))
            r = TeacherRender(out_rgb, out_d, out_hit, out_valid, c)
        rgb[b], d_out[b], hit[b], valid[b], conf_out[b] = r.rgb, r.depth, r.hit, r.valid, c
    return Reprojection(rgb.permute(0, 1, 4, 2, 3).contiguous(), d_out, hit, valid, conf_out)


def reproject_outputs(out: dict, images: torch.Tensor, target_K: torch.Tensor, target_cam_from_world: torch.Tensor,
                      **kwargs) -> Reprojection:
    """`reproject` from a model's own (detached) predictions: out["depth"] [B, S, H, W, 1], out["depth_conf"] and
    the cameras decoded from out["pose_enc"] (the first camera is the world, VGGT's scale)."""
    from model import decode_pose

    for key in ("pose_enc", "depth", "depth_conf"):
        if key not in out:
            raise TeacherError(f"outputs: missing {key!r}; run the model with its camera and depth heads")
    H, W = images.shape[-2:]
    E, Kp = decode_pose(out["pose_enc"].detach().float(), (H, W))
    d = out["depth"].detach().float()[..., 0]
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros(()))
    return reproject(images, d, Kp, E, target_K, target_cam_from_world, out["depth_conf"].detach().float(), **kwargs)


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
        images = batch["images"]                                    # [B, S, 3, H, W]
        tK, tE = batch["target_K"], batch["target_cam_from_world"]  # [B, T, 3, 3], [B, T, 3, 4]
        size = tuple(batch["target_images"].shape[-2:])
        if self.geometry == "predicted":
            r = reproject_outputs(out, images, tK, tE, size=size, grid=self.grid, settings=self.settings)
        else:
            r = reproject(images, batch["depth"], batch["K"], batch["cam_from_world"], tK, tE, size=size,
                          grid=self.grid, settings=self.settings)
        dev = images.device
        return {"rgb": r.rgb.to(dev), "valid": r.valid.to(dev), "depth": r.depth.to(dev)}


def _small_rotation(n: int, max_deg: float) -> torch.Tensor:
    """[n, 3, 3] rotations about uniform random axes by angles uniform in [0, max_deg] (torch's global RNG)."""
    axis = torch.randn(n, 3, dtype=torch.float64)
    axis = axis / axis.norm(dim=1, keepdim=True).clamp_min(1e-12)
    angle = torch.rand(n, dtype=torch.float64) * math.radians(max_deg)
    k = torch.zeros(n, 3, 3, dtype=torch.float64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    eye = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    return eye + torch.sin(angle)[:, None, None] * k + (1 - torch.cos(angle))[:, None, None] * (k @ k)


def perturb_geometry(depth: torch.Tensor, cam_from_world: torch.Tensor, *, scale_error: float = 0.1,
                     depth_noise: float = 0.01, rotation_deg: float = 3.0, translation: float = 0.03,
                     drop_view: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact geometry made to err as predicted geometry does, for one sample (draws from torch's global RNG, so
    a seeded, checkpointed run repeats them): depth [S, H, W] scaled by one factor in exp(+-scale_error) and by
    per-pixel noise exp(N(0, depth_noise)); every camera of cam_from_world [S, 3, 4] but the first (the world)
    turned about its own centre by up to rotation_deg and its centre moved by up to `translation` (the frame's
    units); each view but the first dropped (depth 0) with probability drop_view. Returns (depth, cam_from_world)."""
    S = depth.shape[0]
    d = depth.double()
    d = d * math.exp(float(torch.empty(()).uniform_(-scale_error, scale_error)))
    d = d * torch.exp(torch.randn(d.shape, dtype=torch.float64) * depth_noise)
    E = cam_from_world.double().clone()
    if S > 1:
        dR = _small_rotation(S - 1, rotation_deg)
        R, t = E[1:, :, :3], E[1:, :, 3]
        shift = torch.randn(S - 1, 3, dtype=torch.float64)
        shift = shift / shift.norm(dim=1, keepdim=True).clamp_min(1e-12) * torch.rand(S - 1, 1, dtype=torch.float64)
        R2 = dR @ R
        t2 = (dR @ t[..., None])[..., 0] - (R2 @ (shift * translation)[..., None])[..., 0]
        E[1:] = torch.cat((R2, t2[..., None]), dim=-1)
        drop = torch.rand(S - 1) < drop_view
        d[1:][drop] = 0.0
    d = torch.where(depth > 0, d, torch.zeros_like(d))
    return d.to(depth.dtype), E.to(cam_from_world.dtype)
