"""MitsubaRenderer: physically based, differentiable rendering with Mitsuba 3 behind `render(scene, camera)`.

Conventions (../shared/CONVENTIONS.md), as implemented here (renderers/_mi_scene.py):
- Camera: perspective sensor, to_world = world_from_cam @ diag(-1, -1, 1, 1), fov_axis 'x' with
  fov = 2 atan(W / (2 fx)); fx != fy is rejected (Camera.require_square_pixels).
- Pixel centres: OpenCV pixel centre (u, v) is Mitsuba film position (u + 0.5, v + 0.5), so the principal
  point offsets are -((cx + 0.5) - W/2) / W and -((cy + 0.5) - H/2) / H (CONVENTIONS' (cx - W/2) / W omits the
  half pixel). A Mitsuba pixel is then the same ray as Camera.pixel_rays() and as a GL pixel.
- rgb: path traced with a box filter (spp jittered samples per pixel), except the 'unlit' integrator, which
  point-samples pixel centres like a rasteriser. Textures, vertex colours and Material.color are sRGB and
  decoded to linear (differentiably) for Mitsuba; the render is encoded back to sRGB. Where the camera sees
  nothing, the (sRGB) background is composited in linear light with the film's alpha, unless the scene has an
  environment light (which is then the background).
- Unlit and emitter meshes are area emitters (radiance = linear colour, x intensity for emitters) with a black
  BSDF. The 'unlit' integrator shows them from both sides; other integrators use Mitsuba's one-sided emitters.
- depth / mask / normal: one ray per pixel centre through scene.ray_intersect (never averaged): z-depth =
  t * dot(ray direction, optical axis), mask = hit, normal = the shading normal (interpolated vertex normals,
  Mesh.vertex_normals()) in world space, flipped to face the camera on back faces. Area-light rectangles are
  not part of these.

Mitsuba is imported on first use (renderers._mi_env).
"""
from __future__ import annotations

import numpy as np
import torch

from . import _mi_env, _mi_scene, _mi_unlit
from .camera import Camera
from .color import linear_to_srgb, srgb_to_linear
from .errors import RenderInputError
from .result import RenderResult
from .scene import Scene

INTEGRATORS = ("auto", "prb", "prb_projective", "direct_projective", "unlit", "path", "direct")


def backend_info() -> dict:
    """Which Mitsuba variant the renderers use now and by default, e.g. {'variant': 'llvm_ad_rgb', ...}."""
    return {"backend": "mitsuba", "variant": _mi_env.active_variant(), "default_variant": _mi_env.default_variant()}


class MitsubaRenderer:
    """Path-traced rgb plus exact per-pixel-centre depth / mask / normal AOVs.

    spp, max_depth, seed: path tracing settings (the same seed gives the same noise; with threads=1 two
    renders are bit-identical). integrator: 'auto' (see `integrator_for`), or one of INTEGRATORS.
    threads: Dr.Jit worker threads (a process-wide setting); None leaves it alone.
    variant: Mitsuba variant; None picks cuda_ad_rgb when CUDA is available, else llvm_ad_rgb.

    Differentiable (rgb only; depth, mask, normal never carry gradients), through dr.wrap, w.r.t. torch
    tensors that require grad: Mesh.texture and Mesh.vertex_colors (prb, unlit, and any other integrator),
    and Mesh.vertices. Where it breaks:
    - 'prb', 'unlit', 'path', 'direct' give no visibility (silhouette, occlusion) gradients: vertex positions
      then move the image only through uv / colour interpolation and shading (prb "cannot be used for shape
      optimization"). 'path' and 'direct' differentiate the C++ integrators by plain AD (memory grows with spp).
    - 'prb_projective' / 'direct_projective' add silhouette gradients of the radiance, but the film's alpha
      carries none, so the background colour's share of a silhouette pixel has no gradient: optimise geometry
      against an environment light (or a black background). The image they differentiate is box filtered,
      not point sampled, so an unlit scene renders slightly differently (anti-aliased edges) with them.
    - Material.color, light values, uv, faces and cameras are constants.
    """

    def __init__(self, spp: int = 64, max_depth: int = 6, integrator: str = "auto", seed: int = 0,
                 threads: int | None = None, variant: str | None = None):
        if spp < 1 or max_depth < 1:
            raise RenderInputError(f"MitsubaRenderer: need spp >= 1 and max_depth >= 1, got {spp}, {max_depth}")
        if integrator not in INTEGRATORS:
            raise RenderInputError(f"MitsubaRenderer.integrator: unknown {integrator!r}; use one of {INTEGRATORS}")
        self.spp, self.max_depth, self.integrator, self.seed = int(spp), int(max_depth), integrator, int(seed)
        self.threads, self.variant = threads, variant

    # ----------------------------------------------------------------- planning
    def integrator_for(self, scene: Scene, camera: Camera | None = None) -> str:
        """The integrator `render` uses: the one asked for, or with 'auto': 'unlit' when every mesh is
        unlit (two-sided emission at pixel centres, exact), 'prb' otherwise; when any vertex positions
        require grad, 'direct_projective' (all unlit) or 'prb_projective' instead. `camera` is unused (the
        choice does not depend on it yet) and kept for planners."""
        if self.integrator != "auto":
            return self.integrator
        meshes = [m for m in scene.meshes if m.num_faces]
        geometry = any(m.vertices.requires_grad for m in meshes)
        all_unlit = bool(meshes) and all(m.material.kind == "unlit" for m in meshes)
        if all_unlit:
            return "direct_projective" if geometry else "unlit"
        return "prb_projective" if geometry else "prb"

    def _integrator(self, mi, name: str, unlit_only: bool):
        if name == "unlit":
            return mi.load_dict({"type": _mi_unlit.NAME})
        if name == "direct_projective":  # all-unlit scenes have no indirect (shadow) silhouettes
            return mi.load_dict({"type": "direct_projective", **({"sppi": 0} if unlit_only else {})})
        if name == "direct":
            return mi.load_dict({"type": "direct"})
        return mi.load_dict({"type": name, "max_depth": self.max_depth})

    # ----------------------------------------------------------------- rendering
    def render(self, scene: Scene, camera: Camera) -> RenderResult:
        """rgb: [N, H, W, 3] sRGB; depth: [N, H, W]; mask: [N, H, W] bool; normal: [N, H, W, 3]
        (the leading N only for a batched camera). See the class docstring for what is differentiable."""
        if not isinstance(scene, Scene) or not isinstance(camera, Camera):
            raise RenderInputError("MitsubaRenderer.render: expected (renderers.Scene, renderers.Camera)")
        camera.require_square_pixels("MitsubaRenderer")
        mi, dr = _mi_env.use_variant(self.variant, self.threads)
        built = _mi_scene.build_scene(mi, scene)
        depth, mask, normal = self._aovs(mi, dr, built, camera)
        meshes = [m for m in scene.meshes if m.num_faces]
        unlit_only = bool(meshes) and all(m.material.kind == "unlit" for m in meshes)
        rgba = self._rgba(mi, dr, built, camera, self.integrator_for(scene, camera), unlit_only)  # [N, H, W, 4]
        lin, alpha = rgba[..., :3], rgba[..., 3:]
        if not built.has_environment:  # premultiplied radiance over the background colour
            bg = srgb_to_linear(torch.tensor(scene.background, dtype=torch.float32))
            lin = lin + (1.0 - alpha) * bg
        rgb = linear_to_srgb(lin)
        res = RenderResult(rgb, depth, mask, normal)
        return res if camera.batched else res[0]

    def _rgba(self, mi, dr, built, camera: Camera, integrator_name: str, unlit_only: bool) -> torch.Tensor:
        integrator = self._integrator(mi, integrator_name, unlit_only)
        sensors = [_mi_scene.make_sensor(mi, camera, i, self.spp) for i in range(len(camera))]
        grad_bindings = [b for b in built.bindings if b.value.requires_grad]

        spp = 1 if integrator_name == "unlit" else self.spp  # 'unlit' point-samples pixel centres

        def render_all():
            return tuple(mi.render(built.scene, built.params, sensor=s, integrator=integrator,
                                   seed=self.seed, spp=spp) for s in sensors)

        if not grad_bindings:
            imgs = [torch.from_numpy(np.array(img, dtype=np.float32)) for img in render_all()]
            return torch.stack(imgs)

        device = "cuda" if mi.variant().startswith("cuda") else "cpu"

        @dr.wrap(source="torch", target="drjit")
        def render_from(*values):
            built.set(grad_bindings, values)
            return render_all()

        inputs = [b.value.to(device=device, dtype=torch.float32).contiguous() for b in grad_bindings]
        imgs = render_from(*inputs)
        return torch.stack([img.to("cpu") for img in imgs])

    def _aovs(self, mi, dr, built, camera: Camera):
        """One ray per pixel centre (no jitter): z-depth, hit mask, shading normal turned toward the camera."""
        origins, dirs = camera.pixel_rays()            # [N, 3], [N, H, W, 3]
        N, H, W = len(camera), camera.height, camera.width
        fwd = camera.cam_from_world[:, 2, :3].detach()  # [N, 3] optical axis in world
        depth, mask, normal = [], [], []
        with dr.suspend_grad():
            for i in range(N):
                d = dirs[i].detach().reshape(-1, 3).cpu().numpy().astype(np.float32)     # [HW, 3]
                o = np.broadcast_to(origins[i].detach().cpu().numpy(), d.shape).astype(np.float32)
                ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
                si = built.aov_scene.ray_intersect(ray)
                valid = si.is_valid()
                n = si.sh_frame.n
                n = dr.select(dr.dot(si.n, ray.d) > 0, -n, n)  # face the viewer (back faces too)
                t = dr.select(valid, si.t, 0.0)
                hit = torch.from_numpy(np.array(valid, dtype=bool)).reshape(H, W)
                tt = torch.from_numpy(np.array(t, dtype=np.float32)).reshape(H, W)
                nn = torch.from_numpy(np.array(n, dtype=np.float32).reshape(3, -1).T.copy()).reshape(H, W, 3)
                z = tt * (dirs[i].detach().cpu() * fwd[i].cpu()).sum(-1)               # ray length -> z
                depth.append(torch.where(hit, z, torch.zeros_like(z)))
                mask.append(hit)
                normal.append(torch.where(hit[..., None], nn, torch.zeros_like(nn)))
        return torch.stack(depth), torch.stack(mask), torch.stack(normal)
