"""Small scenes and a run-every-backend helper for the hard-case matrix (8-32 px, low spp)."""
from __future__ import annotations

import torch

from renderers import Camera, Light, Material, Mesh, Scene
from renderers import reference as ref

from .conftest import assert_finite

BACKENDS = ("gl", "mitsuba", "reference")


def quad(x0, x1, y0, y1, z, **mesh_kw) -> Mesh:
    """A z = const quad facing -z (towards an identity camera), uv u along x, v along y."""
    v = torch.tensor([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=torch.float32)
    f = torch.tensor([[0, 2, 1], [0, 3, 2]])
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return Mesh(v, f, uv=uv if "texture" in mesh_kw else mesh_kw.pop("uv", None), **mesh_kw)


def identity_camera(width=16, height=16, f=None) -> Camera:
    f = float(width) if f is None else f
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, torch.eye(3, 4), width, height)


def render(backend: str, scene: Scene, camera: Camera, spp: int = 4, **kw):
    """RenderResult-like dict {rgb, depth, mask, normal} from one backend; all of it checked finite."""
    if backend == "gl":
        from renderers import GLRenderer
        res = GLRenderer(**kw).render(scene, camera)
        out = dict(rgb=res.rgb, depth=res.depth, mask=res.mask, normal=res.normal)
    elif backend == "mitsuba":
        from renderers import MitsubaRenderer
        res = MitsubaRenderer(spp=spp, max_depth=2, seed=0, **kw).render(scene, camera)
        out = dict(rgb=res.rgb, depth=res.depth, mask=res.mask, normal=res.normal)
    elif backend == "reference":
        meshes = [m for m in scene.meshes if m.num_faces]
        if len(meshes) > 1:
            raise NotImplementedError("reference: one mesh at a time")
        if meshes:
            m = meshes[0]
            frags = ref.rasterize(m.vertices, m.faces, camera)
            if m.material.kind == "unlit":
                rgb = ref.shade_unlit(m, camera, scene.background, frags)
            else:
                rgb = torch.zeros(*frags["depth"].shape, 3)
        else:
            n, H, W = len(camera), camera.height, camera.width
            frags = dict(depth=torch.zeros(n, H, W), mask=torch.zeros(n, H, W, dtype=torch.bool))
            rgb = torch.tensor(scene.background).expand(n, H, W, 3)
        out = dict(rgb=rgb, depth=frags["depth"], mask=frags["mask"], normal=None)
    else:
        raise ValueError(backend)
    assert_finite(out["rgb"], out["depth"], out["normal"], names=[f"{backend}.rgb", f"{backend}.depth",
                                                                   f"{backend}.normal"])
    assert (out["depth"] >= 0).all(), f"{backend}: negative depth"
    assert ((out["depth"] > 0) == out["mask"].reshape(out["depth"].shape)).all(), f"{backend}: depth/mask disagree"
    return out


def lit(meshes) -> Scene:
    return Scene(list(meshes), [Light.point((0.0, 0.0, 0.0), (4.0, 4.0, 4.0)), Light.environment((0.1, 0.1, 0.1))])


def unlit_color(mesh_v, mesh_f, color=(0.8, 0.5, 0.3), **kw) -> Mesh:
    return Mesh(mesh_v, mesh_f, material=Material.unlit(color), **kw)
