"""renderers.Scene / Camera -> Mitsuba objects, built from arrays (no files). Colours become linear light here."""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch

from . import _clip
from .camera import Camera
from .color import srgb_to_linear
from .scene import Light, Mesh, Scene

GEOMETRY_KEYS = (".vertex_positions", ".vertex_normals", ".vertex_texcoords")
_BLACK = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
_FLIP_XY = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=torch.float64))


@dataclass
class Binding:
    """A Mitsuba scene parameter fed from a Mesh tensor (what dr.wrap passes in when it requires grad)."""
    key: str
    source: torch.Tensor                 # the Mesh tensor it derives from: what change detection compares
    convert: Callable[[], torch.Tensor]  # -> `value`
    tensor: bool                         # True: set as TensorXf (bitmap data); False: flat Float (mesh buffers)

    @cached_property
    def value(self) -> torch.Tensor:
        """What Mitsuba holds (linear colour, flat layout decided by `tensor`), in torch's graph; computed on first
        use only (vertex normals and colour conversion cost more than a small render when nothing changed)."""
        return self.convert()

    @property
    def requires_grad(self) -> bool:
        return self.source.requires_grad and torch.is_grad_enabled()


@dataclass
class View:
    """What one camera sees of a built scene's geometry (fixed for the scene's life: moved vertices build anew)."""
    clip: tuple[float, float]  # (near, far) along z
    depth: torch.Tensor        # [H, W]
    mask: torch.Tensor         # [H, W] bool
    normal: torch.Tensor       # [H, W, 3]
    sensors: dict = field(default_factory=dict)  # spp -> mi sensor


@dataclass
class BuiltScene:
    scene: object                  # mi.Scene used for rgb
    aov_scene: object              # mi.Scene of the meshes only (area-light rectangles excluded)
    params: object                 # mi.SceneParameters of `scene`
    bindings: list[Binding] = field(default_factory=list)
    has_environment: bool = False
    signature: tuple = ()          # what `update` cannot change in place (see `signature`)
    seams: dict = field(default_factory=dict)  # mi.Mesh id -> [3F] int64 twin directed edge across a seam, or -1
    aov_params: object = None      # mi.SceneParameters of `aov_scene` when it is a scene of its own
    written: dict = field(default_factory=dict)  # key -> copy of the source last written (None: must rewrite)
    texture_keys: dict = field(default_factory=dict)  # mesh name -> key of its bitmap's data
    mi_variant: str = ""           # the Mitsuba variant it was built in
    all_normals: bool = True       # every mesh carries vertex normals (needs_normals)
    views: dict = field(default_factory=dict)  # view_key -> View

    def set(self, bindings, values) -> None:
        """Write drjit values (one per binding, same order) into the scene and update it."""
        import mitsuba as mi
        for b, v in zip(bindings, values):
            self.params[b.key] = v if b.tensor else mi.Float(v.array)
            self.written[b.key] = None  # holds an AD-attached value now: rewrite it detached next time
        self.params.update()

    def holds(self, b: Binding) -> bool:
        """Whether the scene holds b's value: its source equals, by value, the copy last written (version counters
        cannot say so: writes through `.data` or numpy leave them alone)."""
        old, src = self.written.get(b.key), b.source.detach()
        return old is not None and old.shape == src.shape and old.dtype == src.dtype and torch.equal(old, src)

    def changed(self, bindings: list[Binding], suffixes: tuple[str, ...]) -> bool:
        """Whether any binding whose key ends in one of `suffixes` differs from what the scene holds."""
        return any(b.key.endswith(suffixes) and not self.holds(b) for b in bindings)

    def update(self, mi, bindings: list[Binding]) -> None:
        """Take the values of a scene with the same signature: write the tensors that differ from what the scene
        holds (in-place edits count too) and update Mitsuba's scene once. Colours that require grad are left to
        the render, which writes them attached to the graph (`set`); geometry is written here for the AOV pass."""
        changed = []
        for b in bindings:
            if (b.requires_grad and not b.key.endswith(GEOMETRY_KEYS)) or self.holds(b):
                continue
            data = b.value.detach().cpu().numpy().astype(np.float32)
            for params in (self.params, self.aov_params):
                if params is not None and b.key in params:
                    params[b.key] = mi.TensorXf(data) if b.tensor else mi.Float(data.reshape(-1))
            self.written[b.key] = b.source.detach().clone()
            changed.append(b.key)
        self.bindings = bindings
        if changed:
            for params in (self.params, self.aov_params):
                if params is not None:
                    params.update()


def _rgb(c) -> dict:
    return {"type": "rgb", "value": [float(x) for x in c]}


def _flat(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().reshape(-1).numpy()


def _colour_source(mi, mesh: Mesh, scale: float):
    """(mitsuba texture dict, torch value or None, binding kind) for the mesh's colour in linear light."""
    src = mesh.albedo_source()
    if src == "texture":
        lin = _texture_value(mesh, scale)
        tex = {"type": "bitmap", "data": mi.TensorXf(lin.detach().cpu().numpy().astype(np.float32)), "raw": True,
               "filter_type": "bilinear", "wrap_mode": "clamp"}
        return tex, lin, "texture"
    if src == "vertex_colors":
        lin = srgb_to_linear(mesh.vertex_colors) * scale                # [V, 3]
        return {"type": "mesh_attribute", "name": "vertex_color"}, lin, "vertex_colors"
    lin = srgb_to_linear(torch.tensor(mesh.material.color)) * scale
    return _rgb(lin.tolist()), None, "constant"


def _texture_value(mesh: Mesh, scale: float) -> torch.Tensor:
    """[h, w, 3] linear texture as Mitsuba holds it (at least 2 x 2)."""
    lin = srgb_to_linear(mesh.texture) * scale                          # [h, w, 3]
    h, w = lin.shape[:2]
    if h == 1 or w == 1:  # Mitsuba refuses to update a bitmap under 2x2 (gradients); with clamp-to-edge
        lin = lin.repeat(2 if h == 1 else 1, 2 if w == 1 else 1, 1)  # bilinear, repeating changes no lookup
    return lin


def _bsdf_and_emitter(mesh: Mesh, tex: dict) -> tuple[dict, dict | None]:
    m = mesh.material
    if m.kind == "diffuse":
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": tex}}, None
    if m.kind == "rough_conductor":
        return {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": m.roughness,
                                             "material": m.conductor, "specular_reflectance": tex}}, None
    if m.kind == "rough_dielectric":
        return {"type": "roughdielectric", "distribution": "ggx", "alpha": m.roughness,
                "int_ior": m.ior, "ext_ior": 1.0}, None
    return _BLACK, {"type": "area", "radiance": tex}  # unlit and emitter: radiance = colour (x intensity)


def _make_mesh(mi, name: str, vertices: torch.Tensor, faces: torch.Tensor, uv, bsdf: dict,
               emitter: dict | None, vertex_colors: torch.Tensor | None, normals: bool = False):
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(name, vertices.shape[0], faces.shape[0], props, has_vertex_normals=normals,
                   has_vertex_texcoords=uv is not None)
    if vertex_colors is not None:
        mesh.add_attribute("vertex_color", 3, _flat(vertex_colors).tolist())
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(_flat(vertices))
    p["faces"] = mi.UInt32(_flat(faces).astype(np.uint32))
    if uv is not None:
        p["vertex_texcoords"] = mi.Float(_flat(uv))
    p.update()  # Mitsuba's vertex normals where it has them; replaced by ours (bindings) right after
    return mesh


def signature(scene: Scene, projective: bool) -> tuple:
    """What a built scene cannot take in place: everything but the values of vertices, uv, texture, vertex
    colours (faces included, as Mitsuba rebuilds its edge structure from them; compared by value)."""
    meshes = tuple((m.vertices.shape[0], m.num_faces, m.uv is not None, m.albedo_source(),
                    None if m.texture is None else tuple(m.texture.shape), m.material,
                    m.faces.detach().cpu().numpy().tobytes())
                   for m in scene.meshes if m.num_faces and m.vertices.shape[0])
    return meshes, tuple(scene.lights), projective


def needs_normals(mesh: Mesh, projective: bool) -> bool:
    """Whether the Mitsuba mesh carries vertex normals: not for an unlit or emitter mesh under a projective
    integrator, where a normal only decides the side it emits to and an interpolated normal turning away from
    the camera inside a face would make an image edge that silhouette sampling cannot see (it biased geometry
    gradients by 10-60 %). Shaded meshes keep them: flat face normals would put such an edge on every edge."""
    return not (projective and mesh.material.kind in ("unlit", "emitter"))


def mesh_bindings(mesh: Mesh, name: str, key_of_texture: str | None, projective: bool) -> list[Binding]:
    """The tensors one mesh feeds into the scene (converted to what Mitsuba holds), in a fixed order. Vertex
    normals (area-weighted, as GLRenderer's) are computed from the positions in torch's graph, so that how a
    moving vertex turns them reaches the gradient."""
    out = [Binding(f"{name}.vertex_positions", mesh.vertices, lambda: mesh.vertices.reshape(-1), False)]
    if needs_normals(mesh, projective):
        out.append(Binding(f"{name}.vertex_normals", mesh.vertices, lambda: mesh.vertex_normals().reshape(-1), False))
    if mesh.uv is not None:
        out.append(Binding(f"{name}.vertex_texcoords", mesh.uv, lambda: mesh.uv.reshape(-1), False))
    scale = mesh.material.intensity if mesh.material.kind == "emitter" else 1.0
    src = mesh.albedo_source()
    if src == "vertex_colors":
        out.append(Binding(f"{name}.vertex_color", mesh.vertex_colors,
                           lambda: (srgb_to_linear(mesh.vertex_colors) * scale).reshape(-1), False))
    elif src == "texture" and key_of_texture is not None:
        out.append(Binding(key_of_texture, mesh.texture, lambda: _texture_value(mesh, scale), True))
    return out


def scene_bindings(scene: Scene, texture_keys: dict, projective: bool) -> list[Binding]:
    """Bindings of every mesh with faces, named as build_scene names them (texture_keys: name -> bitmap key)."""
    out = []
    for i, mesh in enumerate(scene.meshes):
        if mesh.num_faces and mesh.vertices.shape[0]:
            out += mesh_bindings(mesh, f"mesh{i}", texture_keys.get(f"mesh{i}"), projective)
    return out


def seam_twins(vertices: torch.Tensor, faces: torch.Tensor) -> np.ndarray | None:
    """[3F] for each directed edge 3f + k (faces[f, k] -> faces[f, k + 1]): the directed edge of the face on
    the other side of a seam (an edge between copies of the same positions, a boundary to Mitsuba), else -1.
    None when the mesh has no seam."""
    from .primitives import weld
    index, welded = weld(vertices, faces)
    f = faces.detach().cpu().numpy()
    wf = welded.detach().cpu().numpy()

    def pairs(tri):
        a, b = tri.reshape(-1), np.roll(tri, -1, axis=1).reshape(-1)
        return a.astype(np.int64), b.astype(np.int64)

    n = int(index.max()) + 1 if index.numel() else 0
    a, b = pairs(f)
    m = max(int(f.max()) + 1 if f.size else 0, 1)
    own = {int(x): e for e, x in enumerate(a * m + b)}
    boundary = np.array([int(y) not in own for y in b * m + a])     # no opposite edge among the corners
    wa, wb = pairs(wf)
    welded_edge = {int(x): e for e, x in enumerate(wa * n + wb)}
    twins = np.full(len(a), -1, dtype=np.int64)
    for e in np.nonzero(boundary)[0]:
        t = welded_edge.get(int(wb[e] * n + wa[e]), -1)
        if t >= 0 and boundary[t]:
            twins[e] = t
    return twins if (twins >= 0).any() else None


def build_scene(mi, scene: Scene, projective: bool = False) -> BuiltScene:
    """Meshes with faces become mi.Mesh objects (faceless meshes are skipped); lights become emitters.
    projective: for the projective integrators (no vertex normals, seam tables for silhouette sampling)."""
    shapes, seams = {}, {}
    for i, mesh in enumerate(scene.meshes):
        if mesh.num_faces == 0 or mesh.vertices.shape[0] == 0:
            continue
        name = f"mesh{i}"
        scale = mesh.material.intensity if mesh.material.kind == "emitter" else 1.0
        tex, lin, kind = _colour_source(mi, mesh, scale)
        bsdf, emitter = _bsdf_and_emitter(mesh, tex)
        shapes[name] = _make_mesh(mi, name, mesh.vertices, mesh.faces, mesh.uv, bsdf, emitter,
                                  lin if kind == "vertex_colors" else None, normals=needs_normals(mesh, projective))
        if projective:
            twins = seam_twins(mesh.vertices, mesh.faces)
            if twins is not None:
                seams[name] = twins
    lights = {}
    has_env = False
    for j, light in enumerate(scene.lights):
        lights[f"light{j}"] = _light(mi, light, f"light{j}")
        has_env |= light.kind == "environment"

    mi_scene = mi.load_dict({"type": "scene", **shapes, **lights})
    aov_scene, aov_params = mi_scene, None
    if any(light.kind == "area" for light in scene.lights):
        aov_scene = mi.load_dict({"type": "scene", **shapes})
        aov_params = mi.traverse(aov_scene)
    params = mi.traverse(mi_scene)
    texture_keys = {}
    for name in shapes:  # the bitmap, wherever the material put it (absent for rough_dielectric)
        keys = [k for k in params.keys() if k.startswith(name + ".") and k.endswith(".data")]
        if keys:
            texture_keys[name] = keys[0]
    built = BuiltScene(mi_scene, aov_scene, params, [], has_env, signature(scene, projective), seams, aov_params,
                       texture_keys=texture_keys, mi_variant=mi.variant(),
                       all_normals=all(needs_normals(m, projective) for m in scene.meshes))
    bindings = scene_bindings(scene, texture_keys, projective)
    for b in bindings:  # what the mi.Mesh / bitmap already hold (vertex normals are Mitsuba's, replaced now)
        if not b.key.endswith(".vertex_normals"):
            built.written[b.key] = b.source.detach().clone()
    built.update(mi, bindings)  # in torch's graph: the render reuses the values (Binding.value) for dr.wrap
    return built


def _light(mi, light: Light, name: str):
    if light.kind == "point":
        return {"type": "point", "position": list(light.position), "intensity": _rgb(light.value)}
    if light.kind == "directional":
        return {"type": "directional", "direction": list(light.direction), "irradiance": _rgb(light.value)}
    if light.kind == "environment":
        return {"type": "constant", "radiance": _rgb(light.value)}
    verts, faces = light.rectangle()
    return _make_mesh(mi, name, verts, faces, None, _BLACK, {"type": "area", "radiance": _rgb(light.value)}, None)


def film_offsets(camera: Camera, i: int) -> tuple[float, float]:
    """Mitsuba principal point offsets (fractions of the film) for OpenCV cx, cy of camera i.

    OpenCV pixel centre (u, v) is Mitsuba film coordinate (u + 0.5, v + 0.5), so the principal point sits
    at (cx + 0.5, cy + 0.5) on a film whose centre is (W/2, H/2); Mitsuba's offset has the opposite sign.
    """
    W, H = camera.width, camera.height
    cx, cy = float(camera.K[i, 0, 2]), float(camera.K[i, 1, 2])
    return -((cx + 0.5) - 0.5 * W) / W, -((cy + 0.5) - 0.5 * H) / H


def near_far(scene: Scene, camera: Camera, i: int) -> tuple[float, float]:
    """Clipping distances along z for camera i by GLRenderer's rule (renderers._clip), so that both backends hit
    the same surfaces; (1e-3, 1e3) when no vertex lies in front of the camera."""
    return _clip.near_far(scene, camera.cam_from_world[i]) or (1e-3, 1e3)


def view_key(camera: Camera, i: int) -> tuple:
    """What a View of camera i depends on besides the scene's geometry: size, K and cam_from_world (by value)."""
    params = torch.cat([camera.K[i].reshape(-1), camera.cam_from_world[i].reshape(-1)]).detach().cpu().double()
    return camera.width, camera.height, params.numpy().tobytes()


def make_sensor(mi, camera: Camera, i: int, spp: int, clip: tuple[float, float]):
    """Perspective sensor for camera i: to_world = world_from_cam @ diag(-1, -1, 1, 1), fov along x, box filter,
    clip = (near, far) along z (`near_far`)."""
    W, H = camera.width, camera.height
    fx = float(camera.K[i, 0, 0])
    to_world = camera.world_from_cam[i].detach().double() @ _FLIP_XY  # [4, 4]
    off_x, off_y = film_offsets(camera, i)
    return mi.load_dict({
        "type": "perspective", "fov_axis": "x", "fov": math.degrees(2 * math.atan(0.5 * W / fx)),
        "principal_point_offset_x": off_x, "principal_point_offset_y": off_y,
        "near_clip": float(clip[0]), "far_clip": float(clip[1]),
        "to_world": mi.ScalarTransform4f(to_world.cpu().numpy()),
        "film": {"type": "hdrfilm", "width": W, "height": H, "pixel_format": "rgba",
                 "rfilter": {"type": "box"}, "sample_border": True},  # box filter: no border pixels,
        # but projective integrators then account for shapes entering or leaving the view
        "sampler": {"type": "independent", "sample_count": spp},
    })


_SEAM_DETAIL: dict[str, type] = {}


def seam_aware(mi, integrator, built: BuiltScene) -> None:
    """Make a projective integrator sample primary silhouettes on the welded surface: a seam edge (a boundary
    to Mitsuba, which pairs edges by vertex index) is kept only where the faces on its two sides turn
    opposite ways to the camera, and then once. Indirect silhouettes (prb_projective's shadows) still see
    seams as boundaries (Mitsuba 3.9 samples them in C++)."""
    if mi.variant() not in _SEAM_DETAIL:
        class SeamAwareDetail(mi.ad.ProjectiveDetail):
            seams: dict = {}

            def init_primarily_visible_silhouette(self, scene, sensor):
                super().init_primarily_visible_silhouette(scene, sensor)
                shape_weights = np.array(self.primary_shape_distribution.pmf, dtype=np.float64)
                viewpoint = np.array(sensor.world_transform() @ mi.Point3f(0.0), dtype=np.float64).reshape(-1)[:3]
                for i, shape in enumerate(scene.silhouette_shapes()):
                    twins = self.seams.get(shape.id())
                    if twins is None:
                        continue
                    idx = np.array(self.primary_indices[i], dtype=np.int64)
                    w = np.array(self.primary_distributions[i].pmf, dtype=np.float64)
                    keep = _keep_seam_edges(idx, twins, shape, viewpoint)
                    if not keep.any():  # no silhouette left on this shape: never pick it
                        keep[:1], shape_weights[i] = True, 0.0
                    self.primary_indices[i] = mi.UInt32(idx[keep].astype(np.uint32))
                    self.primary_distributions[i] = mi.DiscreteDistribution(mi.Float(w[keep].astype(np.float32)))
                self.primary_shape_distribution = mi.DiscreteDistribution(mi.Float(shape_weights.astype(np.float32)))

        _SEAM_DETAIL[mi.variant()] = SeamAwareDetail
    detail = _SEAM_DETAIL[mi.variant()](integrator)
    detail.seams = dict(built.seams)
    integrator.proj_detail = detail


def _keep_seam_edges(idx: np.ndarray, twins: np.ndarray, shape, viewpoint: np.ndarray) -> np.ndarray:
    """[len(idx)] bool: which candidate directed edges to keep (every non-seam edge; a seam edge where the
    faces on its two sides face opposite ways from `viewpoint`, the lower-numbered of the pair)."""
    twin = twins[idx]
    seam = twin >= 0
    if not seam.any():
        return np.ones(len(idx), dtype=bool)
    V = np.array(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
    F = np.array(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)

    def facing(edges):
        tri = V[F[edges // 3]]                                           # [n, 3, 3]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return np.einsum("ij,ij->i", n, tri[:, 0] - viewpoint)

    a, b = facing(idx[seam]), facing(twin[seam])
    keep = np.ones(len(idx), dtype=bool)
    keep[seam] = (a * b <= 0) & (idx[seam] < twin[seam])
    return keep
