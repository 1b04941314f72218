"""renderers.Scene / Camera -> Mitsuba objects, built from arrays (no files). Colours become linear light here."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .camera import Camera
from .color import srgb_to_linear
from .scene import Light, Mesh, Scene

_BLACK = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
_FLIP_XY = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=torch.float64))


@dataclass
class Binding:
    """A Mitsuba scene parameter fed from a torch tensor (what dr.wrap passes in when it requires grad)."""
    key: str
    value: torch.Tensor  # already converted: linear colour, flat layout decided by `tensor`
    tensor: bool         # True: set as TensorXf (bitmap data); False: flat Float (mesh buffers)


@dataclass
class BuiltScene:
    scene: object                  # mi.Scene used for rgb
    aov_scene: object              # mi.Scene of the meshes only (area-light rectangles excluded)
    params: object                 # mi.SceneParameters of `scene`
    bindings: list[Binding] = field(default_factory=list)
    has_environment: bool = False

    def set(self, bindings, values) -> None:
        """Write drjit values (one per binding, same order) into the scene and update it."""
        import mitsuba as mi
        for b, v in zip(bindings, values):
            self.params[b.key] = v if b.tensor else mi.Float(v.array)
        self.params.update()


def _rgb(c) -> dict:
    return {"type": "rgb", "value": [float(x) for x in c]}


def _flat(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().reshape(-1).numpy()


def _colour_source(mi, mesh: Mesh, scale: float):
    """(mitsuba texture dict, torch value or None, binding kind) for the mesh's colour in linear light."""
    src = mesh.albedo_source()
    if src == "texture":
        lin = srgb_to_linear(mesh.texture) * scale                      # [h, w, 3]
        h, w = lin.shape[:2]
        if h == 1 or w == 1:  # Mitsuba refuses to update a bitmap under 2x2 (gradients); with clamp-to-edge
            lin = lin.repeat(2 if h == 1 else 1, 2 if w == 1 else 1, 1)  # bilinear, repeating changes no lookup
        tex = {"type": "bitmap", "data": mi.TensorXf(lin.detach().cpu().numpy().astype(np.float32)), "raw": True,
               "filter_type": "bilinear", "wrap_mode": "clamp"}
        return tex, lin, "texture"
    if src == "vertex_colors":
        lin = srgb_to_linear(mesh.vertex_colors) * scale                # [V, 3]
        return {"type": "mesh_attribute", "name": "vertex_color"}, lin, "vertex_colors"
    lin = srgb_to_linear(torch.tensor(mesh.material.color)) * scale
    return _rgb(lin.tolist()), None, "constant"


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
               emitter: dict | None, vertex_colors: torch.Tensor | None):
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(name, vertices.shape[0], faces.shape[0], props, has_vertex_normals=True,
                   has_vertex_texcoords=uv is not None)
    if vertex_colors is not None:
        mesh.add_attribute("vertex_color", 3, _flat(vertex_colors).tolist())
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(_flat(vertices))
    p["faces"] = mi.UInt32(_flat(faces).astype(np.uint32))
    if uv is not None:
        p["vertex_texcoords"] = mi.Float(_flat(uv))
    p.update()  # recomputes vertex normals (Mitsuba's); replaced by ours below when bound
    return mesh


def build_scene(mi, scene: Scene) -> BuiltScene:
    """Meshes with faces become mi.Mesh objects (faceless meshes are skipped); lights become emitters."""
    shapes, bindings_src = {}, []
    for i, mesh in enumerate(scene.meshes):
        if mesh.num_faces == 0 or mesh.vertices.shape[0] == 0:
            continue
        name = f"mesh{i}"
        scale = mesh.material.intensity if mesh.material.kind == "emitter" else 1.0
        tex, lin, kind = _colour_source(mi, mesh, scale)
        bsdf, emitter = _bsdf_and_emitter(mesh, tex)
        normals = mesh.vertex_normals()                                   # [V, 3], differentiable
        shapes[name] = _make_mesh(mi, name, mesh.vertices, mesh.faces, mesh.uv, bsdf, emitter,
                                  lin if kind == "vertex_colors" else None)
        bindings_src.append((name, "vertex_positions", mesh.vertices, False))
        bindings_src.append((name, "vertex_normals", normals, False))
        if kind == "vertex_colors":
            bindings_src.append((name, "vertex_color", lin, False))
        elif kind == "texture":
            bindings_src.append((name, ".data", lin, True))
    lights = {}
    has_env = False
    for j, light in enumerate(scene.lights):
        lights[f"light{j}"] = _light(mi, light, f"light{j}")
        has_env |= light.kind == "environment"

    mi_scene = mi.load_dict({"type": "scene", **shapes, **lights})
    aov_scene = mi_scene
    if any(light.kind == "area" for light in scene.lights):
        aov_scene = mi.load_dict({"type": "scene", **shapes})
    params = mi.traverse(mi_scene)
    bindings = []
    for name, what, value, is_tensor in bindings_src:
        if what == ".data":  # the bitmap, wherever the material put it (absent for rough_dielectric)
            keys = [k for k in params.keys() if k.startswith(name + ".") and k.endswith(".data")]
            if not keys:
                continue
            key = keys[0]
        else:
            key = f"{name}.{what}"
        bindings.append(Binding(key, value, is_tensor))
    built = BuiltScene(mi_scene, aov_scene, params, bindings, has_env)
    with torch.no_grad():  # our own (area-weighted) normals, as the GL backend uses
        for b in bindings:
            if b.key.endswith("vertex_normals"):
                params[b.key] = mi.Float(_flat(b.value))
        params.update()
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


def make_sensor(mi, camera: Camera, i: int, spp: int):
    """Perspective sensor for camera i: to_world = world_from_cam @ diag(-1, -1, 1, 1), fov along x, box filter."""
    W, H = camera.width, camera.height
    fx = float(camera.K[i, 0, 0])
    to_world = camera.world_from_cam[i].detach().double() @ _FLIP_XY  # [4, 4]
    off_x, off_y = film_offsets(camera, i)
    near = 1e-3
    return mi.load_dict({
        "type": "perspective", "fov_axis": "x", "fov": math.degrees(2 * math.atan(0.5 * W / fx)),
        "principal_point_offset_x": off_x, "principal_point_offset_y": off_y,
        "near_clip": near, "far_clip": 1e7,
        "to_world": mi.ScalarTransform4f(to_world.cpu().numpy()),
        "film": {"type": "hdrfilm", "width": W, "height": H, "pixel_format": "rgba",
                 "rfilter": {"type": "box"}, "sample_border": True},  # box filter: no border pixels,
        # but projective integrators then account for shapes entering or leaving the view
        "sampler": {"type": "independent", "sample_count": spp},
    })
