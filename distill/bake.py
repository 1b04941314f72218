"""UV atlas (xatlas in a child process, in spatial chunks) and texture baking from posed source views."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from renderers import Camera, Material, Mesh, Scene

from .errors import DistillError
from .geometry import decimate


class AtlasError(DistillError):
    """xatlas crashed, hung or returned nothing for a mesh; the message says which mesh and what to change."""


class BakeError(DistillError):
    """Inputs that cannot be baked (shapes, sizes, no view sees the mesh)."""


# ----------------------------------------------------------------------------- atlas

@dataclass(frozen=True)
class AtlasSettings:
    """face_budget: decimate above this many faces first (xatlas crashed on 82k and hung on 200k faces whole).
    chunk_faces: split into spatial chunks of at most this many faces, each its own xatlas mesh. xatlas's time
    grows faster than linearly with chunk size: a 200k-face height field took 10 / 12 / 19 / 50 / 151 s with
    chunks of 1k / 2k / 4k / 8k / 25k faces here (2 shared cores); smaller chunks give more seams.
    timeout_s: kill the child after this long. padding: texels between charts at `resolution`."""

    face_budget: int = 50_000
    chunk_faces: int = 2_000
    timeout_s: float = 120.0
    padding: int = 2


def spatial_chunks(vertices: np.ndarray, faces: np.ndarray, chunk_faces: int) -> np.ndarray:
    """Chunk id [F] per face: recursive median splits of face centroids along the longest axis."""
    cent = vertices[faces].mean(1)                                     # [F, 3]
    chunk = np.zeros(len(faces), np.int64)
    stack, next_id = [np.arange(len(faces))], 0
    while stack:
        idx = stack.pop()
        if len(idx) <= chunk_faces:
            chunk[idx] = next_id
            next_id += 1
            continue
        c = cent[idx]
        axis = int(np.argmax(c.max(0) - c.min(0)))
        order = np.argsort(c[:, axis], kind="stable")
        half = len(idx) // 2
        stack += [idx[order[half:]], idx[order[:half]]]
    return chunk


def uv_atlas(mesh: Mesh, resolution: int = 1024, settings: AtlasSettings | None = None) -> Mesh:
    """Mesh (F <= face_budget is the caller's business, see `bake`) → a Mesh with per-vertex uv [V', 2] in [0, 1].

    Vertices are duplicated along chart seams; vertex colours follow. Runs xatlas in a child process:
    a crash or a run past `timeout_s` raises AtlasError naming the mesh and the fix.
    """
    st = settings or AtlasSettings()
    V = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    Fc = mesh.faces.cpu().numpy().astype(np.int64)
    if len(Fc) == 0:
        raise AtlasError(f"{mesh.name}: the mesh has no faces; nothing to unwrap — check the geometry step")
    area = np.linalg.norm(np.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]]), axis=1)
    Fc = Fc[area > 1e-12 * max(float(area.max()), 1e-30)]  # xatlas rejects zero-area faces
    if len(Fc) == 0:
        raise AtlasError(f"{mesh.name}: every face has zero area; nothing to unwrap")
    chunk = spatial_chunks(V, Fc, st.chunk_faces)
    with tempfile.TemporaryDirectory(prefix="distill-xatlas-") as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(src, vertices=V, faces=Fc.astype(np.uint32), chunk=chunk, resolution=np.int64(resolution),
                 padding=np.int64(st.padding))
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([sys.executable, "-m", "distill._xatlas_worker", src, dst], capture_output=True,
                                  timeout=st.timeout_s, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        except subprocess.TimeoutExpired:
            raise AtlasError(
                f"{mesh.name}: xatlas ran past {st.timeout_s:.0f} s on {len(Fc)} faces in {chunk.max() + 1} chunks "
                f"and was stopped; decimate the mesh (AtlasSettings.face_budget) or use smaller chunks "
                f"(chunk_faces={st.chunk_faces}), or raise timeout_s") from None
        if proc.returncode != 0 or not os.path.exists(dst):
            how = (f"was killed by signal {-proc.returncode}" if proc.returncode < 0
                   else f"exited with status {proc.returncode}")
            tail = proc.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
            raise AtlasError(
                f"{mesh.name}: xatlas {how} on {len(Fc)} faces in {chunk.max() + 1} chunks after "
                f"{time.perf_counter() - t0:.1f} s ({tail[0][:200]}); decimate the mesh or lower "
                f"chunk_faces (now {st.chunk_faces}) — xatlas is known to crash on large single meshes")
        out = np.load(dst)
        if int(out["atlas_count"]) != 1:
            raise AtlasError(f"{mesh.name}: xatlas packed the charts into {int(out['atlas_count'])} pages, not one; "
                             f"raise the texture size (now {resolution}) or decimate the mesh")
        verts, faces, uvs, base = [], [], [], 0
        for c in range(int(out["n_chunks"])):
            vmap, fc, uv = out[f"vmapping_{c}"], out[f"faces_{c}"], out[f"uv_{c}"]
            verts.append(vmap)
            faces.append(fc + base)
            uvs.append(uv)
            base += len(vmap)
    vmap = torch.from_numpy(np.concatenate(verts))
    faces_t = torch.from_numpy(np.concatenate(faces))
    uv_t = torch.from_numpy(np.concatenate(uvs)).clamp(0, 1)
    if faces_t.numel() == 0:
        raise AtlasError(f"{mesh.name}: xatlas returned no faces for {len(Fc)} input faces; "
                         "clean the mesh (degenerate or non-manifold faces) and retry")
    vc = mesh.vertex_colors.detach()[vmap] if mesh.vertex_colors is not None else None
    return Mesh(mesh.vertices.detach()[vmap], faces_t, uv=uv_t, vertex_colors=vc, material=mesh.material,
                name=mesh.name)


# ----------------------------------------------------------------------------- baking

@dataclass(frozen=True)
class BakeSettings:
    """depth_tol: a texel is visible in a view when |z - rendered depth| <= depth_tol * z.
    min_cos: ignore views that see the surface at more than acos(min_cos) from its normal.
    angle_power: weight = confidence * cos^angle_power (sharpens the blend towards the most frontal view).
    chunk_texels: texels projected at once (bounds memory at 4096²)."""

    depth_tol: float = 0.01
    min_cos: float = 0.15
    angle_power: float = 4.0
    chunk_texels: int = 1 << 21
    atlas: AtlasSettings = AtlasSettings()


@dataclass(frozen=True)
class BakeResult:
    """mesh: with uv [V, 2] and texture [size, size, 3] sRGB, unlit material.
    confidence: [size, size] blended confidence of the views that saw each texel (0 where none did; padded into
    the gutter around charts). seen: [size, size] bool texels that at least one view saw.
    atlas_s, bake_s: seconds spent in xatlas and in baking."""

    mesh: Mesh
    confidence: torch.Tensor
    seen: torch.Tensor
    atlas_s: float
    bake_s: float


def _sample(img: torch.Tensor, pix: torch.Tensor, mode: str) -> torch.Tensor:
    """img [C, H, W], pix [P, 2] OpenCV pixel coordinates → [P, C] (border values outside)."""
    C, H, W = img.shape
    g = torch.stack([2 * pix[:, 0] / max(W - 1, 1) - 1, 2 * pix[:, 1] / max(H - 1, 1) - 1], -1)
    out = F.grid_sample(img[None], g[None, None], mode=mode, padding_mode="border", align_corners=True)
    return out[0, :, 0].T


def pull_push(color: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Fill texels with weight 0 from a pyramid of weighted averages. color [h, w, C], weight [h, w] → [h, w, C]."""
    levels = [(color * weight[..., None], weight)]
    while max(levels[-1][1].shape) > 1:
        cw, w = levels[-1]
        h, wd = w.shape
        ph, pw = h % 2, wd % 2
        cw = F.pad(cw.permute(2, 0, 1), (0, pw, 0, ph)).permute(1, 2, 0)
        w = F.pad(w, (0, pw, 0, ph))
        H2, W2 = w.shape[0] // 2, w.shape[1] // 2
        cw2 = cw.reshape(H2, 2, W2, 2, -1).sum((1, 3))
        w2 = w.reshape(H2, 2, W2, 2).sum((1, 3))
        scale = 1.0 / w2.clamp_min(1.0)  # keep weights <= 1 so coverage means "has a value"
        levels.append((cw2 * scale[..., None], w2 * scale))
    cw, w = levels[-1]
    out = cw / w.clamp_min(1e-12)[..., None]
    for cw, w in reversed(levels[:-1]):
        h, wd = w.shape
        up = out.repeat_interleave(2, 0).repeat_interleave(2, 1)[:h, :wd]
        a = w.clamp(0, 1)[..., None]
        own = cw / w.clamp_min(1e-12)[..., None]
        out = torch.where(w[..., None] > 0, a * own + (1 - a) * up, up)
    return out


def bake(mesh: Mesh, images, cameras: Camera, confidence=None, size: int = 1024,
         settings: BakeSettings | None = None) -> BakeResult:
    """Unwrap `mesh` and bake a texture from S posed views.

    mesh: any Mesh (decimated to settings.atlas.face_budget first when larger); images: [S, H, W, 3] sRGB in
    [0, 1]; cameras: S cameras of W x H; confidence: [S, H, W] >= 0 or None (all 1); size: texels a side,
    16..8192 (512..4096 in practice). Visibility per view comes from a GL depth render of the mesh itself.
    """
    from renderers import GLRenderer

    st = settings or BakeSettings()
    imgs = _as(images, "images")
    if imgs.dim() != 4 or imgs.shape[-1] != 3:
        raise BakeError(f"images: expected [S, H, W, 3] sRGB in [0, 1], got {list(imgs.shape)}")
    S, H, W, _ = imgs.shape
    if not isinstance(cameras, Camera) or len(cameras) != S or (cameras.width, cameras.height) != (W, H):
        raise BakeError(f"cameras: need {S} cameras of {W}x{H} for images {list(imgs.shape)}, got {cameras!r}")
    conf = torch.ones(S, H, W) if confidence is None else _as(confidence, "confidence")
    if conf.shape != (S, H, W):
        raise BakeError(f"confidence: expected [S, H, W] = {[S, H, W]}, got {list(conf.shape)}")
    if not isinstance(size, int) or not 16 <= size <= 8192:
        raise BakeError(f"size: expected an int texture size in [16, 8192] texels, got {size!r}")
    if mesh.num_faces == 0:
        raise BakeError(f"{mesh.name}: the mesh has no faces; nothing to bake")
    t0 = time.perf_counter()
    if mesh.num_faces > st.atlas.face_budget:
        mesh = decimate(mesh, st.atlas.face_budget)
    uv_mesh = uv_atlas(mesh, size, st.atlas)
    uv_mesh = Mesh(uv_mesh.vertices, uv_mesh.faces, uv=uv_mesh.uv, material=Material.unlit(), name=mesh.name)
    t1 = time.perf_counter()

    gl = GLRenderer()
    pos, nrm, covered = gl.rasterize_uv(uv_mesh, size)                       # [h, w, 3], [h, w, 3], [h, w]
    depth = gl.render(Scene(meshes=[uv_mesh]), cameras).depth               # [S, H, W] (or [H, W])
    depth = depth.reshape(S, H, W)
    P, N = pos[covered], nrm[covered]                                        # [T, 3]
    T = P.shape[0]
    csum, wsum, confsum = torch.zeros(T, 3), torch.zeros(T), torch.zeros(T)
    centers = cameras.centers.detach().float()
    K_all, E_all = cameras.K.detach().float(), cameras.cam_from_world.detach().float()
    src = torch.cat([conf[:, None], imgs.permute(0, 3, 1, 2)], 1).contiguous()   # [S, 4, H, W]: conf, rgb
    for s in range(S):
        K, R, t = K_all[s], E_all[s, :, :3], E_all[s, :, 3]
        for a in range(0, T, st.chunk_texels):
            p, n = P[a:a + st.chunk_texels], N[a:a + st.chunk_texels]
            view = centers[s] - p
            cos = (n * view).sum(1) / view.norm(dim=1).clamp_min(1e-12)
            ii = torch.nonzero(cos >= st.min_cos)[:, 0]                         # facing the camera enough
            pc = p[ii] @ R.T + t
            z = pc[:, 2]
            zs = z.clamp_min(1e-12)
            u = K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2]
            v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
            inb = (z > 0) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
            ii, z, pix = ii[inb], z[inb], torch.stack([u[inb], v[inb]], 1)
            d = _sample(depth[s][None], pix, "nearest")[:, 0]
            vis = (d > 0) & ((z - d).abs() <= st.depth_tol * z)
            if not vis.any():
                continue
            ii, pix = ii[vis], pix[vis]
            smp = _sample(src[s], pix, "bilinear")                              # [P, 4]
            c = smp[:, 0].clamp_min(0)
            w = c * cos[ii].clamp_min(0) ** st.angle_power
            ii = ii + a
            csum.index_add_(0, ii, smp[:, 1:] * w[:, None])
            wsum.index_add_(0, ii, w)
            confsum.index_add_(0, ii, c * w)
    seen_t = wsum > 0
    if not seen_t.any():
        raise BakeError(f"{mesh.name}: no texel is visible in any of the {S} views (or all confidence is 0); "
                        "check that the cameras look at the mesh and share its frame")
    h, w = covered.shape
    color = torch.zeros(h, w, 3)
    weight = torch.zeros(h, w)
    cmap = torch.zeros(h, w)
    color[covered] = csum / wsum.clamp_min(1e-20)[:, None]
    weight[covered] = seen_t.float()
    cmap[covered] = torch.where(seen_t, confsum / wsum.clamp_min(1e-20), torch.zeros(()))
    seen = weight > 0
    texture = pull_push(color, weight).clamp(0, 1)
    pad = max(1, st.atlas.padding)  # carry confidence into the gutter so bilinear lookups at seams keep it
    grown = F.max_pool2d(cmap[None, None], 2 * pad + 1, stride=1, padding=pad)[0, 0]
    cmap = torch.where(covered, cmap, grown)
    out = Mesh(uv_mesh.vertices, uv_mesh.faces, uv=uv_mesh.uv, texture=texture, material=Material.unlit(),
               name=mesh.name)
    return BakeResult(out, cmap, seen, t1 - t0, time.perf_counter() - t1)


def _as(x, name: str) -> torch.Tensor:
    if x is None:
        raise BakeError(f"{name}: got None; pass an array")
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.float().cpu()


# ----------------------------------------------------------------------------- refinement

@dataclass(frozen=True)
class RefineResult:
    """mesh: the input mesh with the optimised texture. losses: per step, the confidence-weighted mean squared
    error between Mitsuba renders and the source views on the pixels the mesh covers (sRGB)."""

    mesh: Mesh
    losses: list


def refine_texture(mesh: Mesh, images, cameras: Camera, confidence=None, *, steps: int = 20, lr: float = 0.02,
                   spp: int = 1, views_per_step: int | None = None, seed: int = 0) -> RefineResult:
    """Optimise `mesh.texture` with Adam so that MitsubaRenderer's renders match the source views.

    mesh: with uv and texture [h, w, 3] (e.g. from `bake`); images: [S, H, W, 3] sRGB; cameras: S cameras with
    square pixels (Mitsuba's requirement); confidence: [S, H, W] per-pixel weights or None.
    Differentiable w.r.t. the texture only (Mitsuba, 'auto' integrator: 'unlit' for unlit meshes, else prb);
    geometry, uv and cameras are constants. The texture is kept in [0, 1] by clamping after each step.
    views_per_step: a seeded random subset of views per step (None: all).
    """
    from renderers import GLRenderer, MitsubaRenderer

    imgs = _as(images, "images")
    if mesh.texture is None or mesh.uv is None:
        raise BakeError(f"{mesh.name}: refine_texture needs a mesh with uv and a texture; run bake() first")
    if imgs.dim() != 4 or imgs.shape[-1] != 3:
        raise BakeError(f"images: expected [S, H, W, 3] sRGB in [0, 1], got {list(imgs.shape)}")
    S, H, W, _ = imgs.shape
    if not isinstance(cameras, Camera) or len(cameras) != S or (cameras.width, cameras.height) != (W, H):
        raise BakeError(f"cameras: need {S} cameras of {W}x{H} for images {list(imgs.shape)}, got {cameras!r}")
    if steps < 1 or lr <= 0:
        raise BakeError(f"steps, lr: need steps >= 1 and lr > 0, got {steps}, {lr}")
    conf = torch.ones(S, H, W) if confidence is None else _as(confidence, "confidence").reshape(S, H, W)
    hit = GLRenderer().render(Scene(meshes=[mesh]), cameras).mask.reshape(S, H, W)
    weight = conf * hit                                                      # [S, H, W]
    tex = mesh.texture.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([tex], lr=lr)
    g = torch.Generator().manual_seed(seed)
    mi = MitsubaRenderer(spp=spp, seed=seed)
    losses = []
    for _ in range(steps):
        idx = torch.arange(S) if not views_per_step or views_per_step >= S else \
            torch.randperm(S, generator=g)[:views_per_step]
        cam = Camera(cameras.K[idx], cameras.cam_from_world[idx], W, H)
        m = Mesh(mesh.vertices.detach(), mesh.faces, uv=mesh.uv, texture=tex, material=mesh.material, name=mesh.name)
        rgb = mi.render(Scene(meshes=[m]), cam).rgb.reshape(len(idx), H, W, 3)
        w = weight[idx]
        loss = (w[..., None] * (rgb - imgs[idx]) ** 2).sum() / (3 * w.sum()).clamp_min(1e-12)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            tex.clamp_(0, 1)
        losses.append(float(loss.detach()))
    out = Mesh(mesh.vertices.detach(), mesh.faces, uv=mesh.uv, texture=tex.detach(), material=mesh.material,
               name=mesh.name)
    return RefineResult(out, losses)
