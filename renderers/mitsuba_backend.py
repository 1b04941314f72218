"""MitsubaRenderer: physically based, differentiable rendering with Mitsuba 3 behind `render(scene, camera)`.

Conventions (docs/conventions.md), as implemented here (renderers/_mi_scene.py):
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
- Clipping: near / far along z per camera by GLRenderer's rule (renderers._clip), in the colour pass (the
  sensor) and in the depth / mask / normal pass alike, so that both backends hit the same surfaces.
- depth / mask / normal: one ray per pixel centre through scene.ray_intersect (never averaged): z-depth =
  t * dot(ray direction, optical axis), mask = hit, normal = Mesh.vertex_normals() interpolated at the hit
  in world space, flipped to face the camera on back faces. Area-light rectangles are not part of these.

Mitsuba is imported on first use (renderers._mi_env).
"""
from __future__ import annotations

import numpy as np
import torch

from . import _mi_env, _mi_scene, _mi_shadow, _mi_unlit
from .camera import Camera
from .color import linear_to_srgb, srgb_to_linear
from .errors import RenderInputError
from .result import RenderResult
from .scene import Scene

INTEGRATORS = ("auto", "prb", "prb_projective", "direct_projective", "unlit", "path", "direct")
PROJECTIVE = ("prb_projective", "direct_projective")
_MAX_VIEWS = 256  # views kept per built scene (their AOVs and sensors)


def backend_info() -> dict:
    """Which Mitsuba variant the renderers use now and by default, e.g. {'variant': 'llvm_ad_rgb', ...}."""
    return {"backend": "mitsuba", "variant": _mi_env.active_variant(), "default_variant": _mi_env.default_variant()}


class MitsubaRenderer:
    """Path-traced rgb plus exact per-pixel-centre depth / mask / normal AOVs.

    spp, max_depth, seed: path tracing settings (the same seed gives the same noise; with threads=1 two
    renders are bit-identical). integrator: 'auto' (see `integrator_for`), or one of INTEGRATORS.
    threads: Dr.Jit worker threads (a process-wide setting); None leaves it alone.
    variant: Mitsuba variant; None picks cuda_ad_rgb when CUDA is available, else llvm_ad_rgb.
    shadow_edges: under the projective integrators, add the gradient of point lights' moving shadow edges, which
    Mitsuba leaves out (renderers._mi_shadow; experimental, off by default; docs/gradients.md).
    weld_gradient: under the projective integrators, with vertices that require grad, take the geometry gradient
    from a welded copy of every mesh with UV seams (copies of a position merged, the texture sampled into vertex
    colours), while the image, its depth / mask / normal and every colour gradient stay the mesh's own: two
    renders a call. Mitsuba's shadow silhouettes treat seams as boundaries; the copy has none (off by default;
    docs/gradients.md has what it measures).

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
    Geometry gradients (the projective integrators), what they rest on and where they are poor:
    - Silhouettes are sampled on the welded surface: edges between copies of one position (UV seams, poles)
      count as silhouettes only where the faces on their two sides turn opposite ways to the camera (primary
      visibility; shadows under 'prb_projective' still see seams as boundaries). Any other image edge inside
      a surface gets no boundary term: a colour that jumps across a UV seam (bake seams carry continuous
      colour, up to a texel), and interpolated normals turning away inside a face, which is why unlit and
      emitter meshes carry no vertex normals there. Shaded meshes keep their vertex normals, computed from
      the positions in torch's graph.
    - A rough adjoint (an sRGB loss over a black background, whose slope at 0 is steep, or per-pixel noisy
      weights) makes the silhouette estimate noisy and biased at low spp (21 % off in linear light on a
      measured case). Remedies: take the loss in linear light (`renderers.color.srgb_to_linear(res.rgb)`; the
      round trip is exact and leaves Mitsuba a smooth adjoint), smooth the loss's weights, raise spp (it sets
      the silhouette samples too). `distill bench fd` prints the gradient error on real meshes.
    - Point lights' shadow edges have no derivative in Mitsuba (a point light is never hit by a sampled direction,
      so its indirect silhouette pass finds nothing): a cast shadow that moves gives 0 (shadow_edges=True adds
      the term). On lit, welded real meshes AD is 20-45 % off FD (docs/gradients.md, distill bench fd).
    - Known to be off ('prb_projective', lit): seams of a mesh that casts shadows on itself (a torus), whose
      shadow silhouettes Mitsuba samples in C++ with seam edges as boundaries (30-40 % off; a welded mesh with
      vertex colours 10 %); and a shaded mesh turning in place (a sphere about its centre, the image changing
      only inside the surface), whose interior derivative is biased (2x on one axis, the same under 'prb').
    The built Mitsuba scene is kept between calls and updated in place (mi.traverse parameters) when only the
    values of textures or vertex colours changed (compared by value, in-place edits included); moved vertices
    or uv, and anything else (faces, materials, lights, mesh count or sizes, integrator family), build it anew.
    Per camera (by value), the clip range, depth / mask / normal and the Mitsuba sensor are kept with the built
    scene, whose geometry does not change: an optimisation of colours renders only its rgb after the first step.
    """

    def __init__(self, spp: int = 64, max_depth: int = 6, integrator: str = "auto", seed: int = 0,
                 threads: int | None = None, variant: str | None = None, shadow_edges: bool = False,
                 weld_gradient: bool = False):
        if spp < 1 or max_depth < 1:
            raise RenderInputError(f"MitsubaRenderer: need spp >= 1 and max_depth >= 1, got {spp}, {max_depth}")
        if integrator not in INTEGRATORS:
            raise RenderInputError(f"MitsubaRenderer.integrator: unknown {integrator!r}; use one of {INTEGRATORS}")
        self.spp, self.max_depth, self.integrator, self.seed = int(spp), int(max_depth), integrator, int(seed)
        self.threads, self.variant = threads, variant
        self.shadow_edges = bool(shadow_edges)
        self.weld_gradient = bool(weld_gradient)
        self._built = None  # the last scene built, kept for the next call (see _scene)
        self._parts = None  # weld_gradient: (renderer of the image, renderer of the welded copy)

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
        name = self.integrator_for(scene, camera)
        if self.weld_gradient and name in PROJECTIVE:
            welded = _welded_copy(scene)
            if welded is not None:
                return self._render_weld_gradient(scene, welded, camera)
        built = self._scene(mi, scene, name in PROJECTIVE)
        views = self._views(mi, dr, built, scene, camera)
        meshes = [m for m in scene.meshes if m.num_faces]
        unlit_only = bool(meshes) and all(m.material.kind == "unlit" for m in meshes)
        rgba = self._rgba(mi, dr, built, camera, views, name, unlit_only)  # [N, H, W, 4]
        lin, alpha = rgba[..., :3], rgba[..., 3:]
        if self.shadow_edges and name in PROJECTIVE and not unlit_only and \
                (name == "direct_projective" or self.max_depth >= 2):
            edges = _mi_shadow.shadow_edge_images(mi, dr, built, scene, camera, self.seed)
            if edges is not None:  # zero in value: the shadow edges of point lights, for the gradient only
                lin = lin + torch.stack(edges).to(lin.device)
        if not built.has_environment:  # premultiplied radiance over the background colour
            bg = srgb_to_linear(torch.tensor(scene.background, dtype=torch.float32))
            lin = lin + (1.0 - alpha) * bg
        rgb = linear_to_srgb(lin)
        res = RenderResult(rgb, *(torch.stack([getattr(v, k) for v in views]) for k in ("depth", "mask", "normal")))
        return res if camera.batched else res[0]

    def _render_weld_gradient(self, scene: Scene, welded: Scene, camera: Camera) -> RenderResult:
        """The image (and its colour gradients) of `scene` with its geometry detached, plus the welded copy's
        geometry gradient: rgb = image + (copy - copy.detach()), equal in value to the image."""
        if self._parts is None:
            settings = dict(spp=self.spp, max_depth=self.max_depth, integrator=self.integrator, seed=self.seed,
                            threads=self.threads, variant=self.variant, shadow_edges=self.shadow_edges)
            self._parts = (MitsubaRenderer(**settings), MitsubaRenderer(**settings))
        image, copy = self._parts
        detached = Scene([_with(m, vertices=m.vertices.detach()) for m in scene.meshes], scene.lights,
                         scene.background)
        res = image.render(detached, camera)
        geo = copy.render(welded, camera).rgb
        return RenderResult(res.rgb + (geo - geo.detach()), res.depth, res.mask, res.normal)

    def _scene(self, mi, scene: Scene, projective: bool):
        """The built Mitsuba scene: the one kept from the last call, its tensors updated in place, when only
        colour values changed (signature and geometry equal); else a fresh build, which is then kept."""
        built = self._built
        if built is not None and built.mi_variant == mi.variant() and \
                built.signature == _mi_scene.signature(scene, projective):
            bindings = _mi_scene.scene_bindings(scene, built.texture_keys, projective)  # this call's graph
            if not built.changed(bindings, _mi_scene.GEOMETRY_KEYS):  # moved geometry: an in-place update
                built.update(mi, bindings)  # rendered 3x slower than a fresh build (LLVM)
                return built
        built = self._built = _mi_scene.build_scene(mi, scene, projective)
        return built

    def _views(self, mi, dr, built, scene: Scene, camera: Camera) -> list:
        """[_mi_scene.View] per camera: kept with the built scene (its geometry does not change), else computed."""
        out, missing = [], []
        for i in range(len(camera)):
            key = _mi_scene.view_key(camera, i)
            out.append(built.views.get(key))
            if out[-1] is None:
                missing.append((i, key))
        if missing:
            if len(built.views) + len(missing) > _MAX_VIEWS:
                built.views.clear()
            clips = [_mi_scene.near_far(scene, camera, i) for i, _ in missing]
            aovs = self._aovs(mi, dr, built, scene, camera, [i for i, _ in missing], clips)
            for (i, key), clip, aov in zip(missing, clips, aovs):
                out[i] = built.views[key] = _mi_scene.View(clip, *aov)
        return out

    def _rgba(self, mi, dr, built, camera: Camera, views, integrator_name: str, unlit_only: bool) -> torch.Tensor:
        integrator = self._integrator(mi, integrator_name, unlit_only)
        if integrator_name in PROJECTIVE:
            _mi_scene.seam_aware(mi, integrator, built)
        sensors = []
        for i, v in enumerate(views):
            if self.spp not in v.sensors:
                v.sensors[self.spp] = _mi_scene.make_sensor(mi, camera, i, self.spp, v.clip)
            sensors.append(v.sensors[self.spp])
        grad_bindings = [b for b in built.bindings if b.requires_grad]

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

    def _aovs(self, mi, dr, built, scene: Scene, camera: Camera, index: list[int], clips) -> list[tuple]:
        """For cameras `index`: one ray per pixel centre (no jitter) from the near plane to the far plane
        (`clips`, as the colour pass and GLRenderer clip): [(z-depth [H, W], hit mask [H, W], shading normal
        turned toward the camera [H, W, 3])]."""
        origins, dirs = camera.pixel_rays()            # [N, 3], [N, H, W, 3]
        H, W = camera.height, camera.width
        fwd = camera.cam_from_world[:, 2, :3].detach()  # [N, 3] optical axis in world
        out = []
        with dr.suspend_grad(), torch.no_grad():
            for i, (near, far) in zip(index, clips):
                d = dirs[i].detach().reshape(-1, 3).cpu().double()                     # [HW, 3]
                cos = d @ fwd[i].cpu().double()                                       # [HW] z per unit length
                o = origins[i].detach().cpu().double() + d * (near / cos)[:, None]    # on the near plane
                o, dd = o.numpy().astype(np.float32), d.numpy().astype(np.float32)
                ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(dd[:, 0], dd[:, 1], dd[:, 2]))
                ray.maxt = mi.Float(((far - near) / cos).numpy().astype(np.float32))
                si = built.aov_scene.ray_intersect(ray)
                hit = torch.from_numpy(np.array(si.is_valid(), dtype=bool))
                t = torch.from_numpy(np.array(dr.select(si.is_valid(), si.t, 0.0), dtype=np.float64))
                z = (near + t * cos).float()
                if built.all_normals:  # Mitsuba interpolates our vertex normals
                    n = dr.select(dr.dot(si.n, ray.d) > 0, -si.sh_frame.n, si.sh_frame.n)  # face the viewer
                    nn = torch.from_numpy(np.array(n, dtype=np.float32).reshape(3, -1).T.copy())
                    nn = torch.where(hit[:, None], nn, torch.zeros_like(nn))
                else:
                    nn = self._normals(mi, dr, built, scene, si, torch.from_numpy(o).double() + t[:, None] * d,
                                       hit, dd)
                out.append((torch.where(hit, z, torch.zeros_like(z)).reshape(H, W), hit.reshape(H, W),
                            nn.reshape(H, W, 3)))
        return out

    @staticmethod
    def _normals(mi, dr, built, scene: Scene, si, points, hit, dirs) -> torch.Tensor:
        """For meshes built without vertex normals (see _mi_scene.needs_normals).
        [HW, 3] the mesh's area-weighted vertex normals (Mesh.vertex_normals) interpolated at the hit points
        `points` [HW, 3] (float64), turned toward the viewer (back faces too); 0 where nothing was hit."""
        out = torch.zeros(points.shape[0], 3, dtype=torch.float64)
        prim = torch.from_numpy(np.array(si.prim_index, dtype=np.int64))
        geo = torch.from_numpy(np.array(si.n, dtype=np.float64).reshape(3, -1).T.copy())  # [HW, 3]
        shapes = {s.id(): s for s in built.aov_scene.shapes()}
        for i, mesh in enumerate(scene.meshes):
            shape = shapes.get(f"mesh{i}")
            if shape is None:
                continue
            on = hit & torch.from_numpy(np.array(si.shape == mi.ShapePtr(shape), dtype=bool))
            if not on.any():
                continue
            v = mesh.vertices.detach().cpu().double()
            tri = mesh.faces.cpu()[prim[on]]                                    # [n, 3]
            a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
            du, dv, rel = b - a, c - a, points[on] - a
            d11, d12, d22 = (du * du).sum(-1), (du * dv).sum(-1), (dv * dv).sum(-1)
            e1, e2 = (du * rel).sum(-1), (dv * rel).sum(-1)
            inv = 1.0 / (d11 * d22 - d12 * d12).clamp_min(1e-300)
            bu, bv = (d22 * e1 - d12 * e2) * inv, (d11 * e2 - d12 * e1) * inv
            vn = mesh.vertex_normals().detach().cpu().double()
            n = (1 - bu - bv)[:, None] * vn[tri[:, 0]] + bu[:, None] * vn[tri[:, 1]] + bv[:, None] * vn[tri[:, 2]]
            out[on] = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        d = torch.from_numpy(dirs).double()
        flip = ((geo * d).sum(-1) > 0)[:, None]                                 # face the viewer
        return torch.where(flip, -out, out).float()


def _with(mesh, **changes):
    """A copy of renderers.Mesh `mesh` with some of its fields replaced."""
    from .scene import Mesh
    fields = dict(vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv, texture=mesh.texture,
                  vertex_colors=mesh.vertex_colors, material=mesh.material, name=mesh.name, closed=mesh.closed)
    return Mesh(**(fields | changes))


def _welded_copy(scene: Scene) -> Scene | None:
    """For MitsubaRenderer(weld_gradient=True): the scene with each mesh whose vertices require grad and share
    positions (UV seams, poles) welded (renderers.primitives.weld; positions the mean of their copies, so the
    gradient reaches every copy), its texture sampled at the vertices' uv into vertex colours (the mean of a
    position's copies; constants); None when no mesh has a seam."""
    from .primitives import weld, weld_positions
    from .reference import bilinear_sample

    meshes, changed = [], False
    for m in scene.meshes:
        if not (m.num_faces and m.vertices.requires_grad):
            meshes.append(m)
            continue
        index, faces = weld(m.vertices, m.faces)
        n = int(index.max()) + 1
        if n == m.vertices.shape[0]:
            meshes.append(m)
            continue
        changed = True
        with torch.no_grad():
            if m.texture is not None and m.uv is not None:
                colour = bilinear_sample(m.texture.float(), m.uv.float())
            elif m.vertex_colors is not None:
                colour = m.vertex_colors.float()
            else:
                colour = None
            if colour is not None:
                colour = weld_positions(colour, index).clamp(0, 1)
        meshes.append(_with(m, vertices=weld_positions(m.vertices, index), faces=faces, uv=None, texture=None,
                            vertex_colors=colour))
    return Scene(meshes, scene.lights, scene.background) if changed else None
