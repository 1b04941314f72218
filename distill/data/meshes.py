"""A user's own mesh as a scene to render datasets of: OBJ (+MTL, textures), glTF / GLB, PLY (vertex colours),
through trimesh, brought to the project's world (z up, metres) and framed like a procedural scene.

    meshes = load_mesh("bunny.obj", up="y")                 # [renderers.Mesh], z up, on the ground, radius 1
    proc = mesh_scene(meshes, seed=0)                       # a ProceduralScene: orbit / varied rigs frame it
    cams = proc.varied(8, 126, 126)

`distill render-dataset --mesh FILE` is the command for it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from renderers import Material, Mesh, Scene
from renderers import primitives as prim

from ..errors import DistillError
from . import textures
from .scenes import ProceduralScene, draw_lights

UP_AXES = ("y", "z")
MESH_FORMATS = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")

# y up -> z up: a proper rotation (x, y, z) -> (x, -z, y), so faces keep their winding
_Y_TO_Z = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _texture_of(material) -> tuple[np.ndarray | None, np.ndarray]:
    """(texture [h, w, 3] sRGB float or None, constant colour [3] sRGB) of a trimesh material."""
    image = getattr(material, "image", None)  # SimpleMaterial (OBJ / MTL)
    factor = getattr(material, "diffuse", None)
    if image is None and hasattr(material, "baseColorTexture"):  # PBRMaterial (glTF)
        image, factor = material.baseColorTexture, material.baseColorFactor
    colour = np.ones(3) if factor is None else np.asarray(factor, dtype=np.float64).reshape(-1)[:3]
    if colour.max() > 1.0:
        colour = colour / 255.0
    if image is None:
        return None, colour
    tex = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    return tex * colour.astype(np.float32)[None, None], colour


def _convert(tm, name: str) -> Mesh:
    """One trimesh.Trimesh -> renderers.Mesh (uv v flipped to the first texture row, colours sRGB)."""
    V = torch.as_tensor(np.asarray(tm.vertices), dtype=torch.float32)
    F = torch.as_tensor(np.asarray(tm.faces), dtype=torch.int64)
    visual = tm.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture" and getattr(visual, "uv", None) is not None and len(visual.uv) == len(V):
        tex, colour = _texture_of(visual.material)
        uv = torch.as_tensor(np.asarray(visual.uv), dtype=torch.float32)
        uv = torch.stack((uv[:, 0], 1.0 - uv[:, 1]), -1)  # trimesh keeps v up (OBJ style)
        if tex is not None:
            return Mesh(V, F, uv=uv, texture=torch.from_numpy(np.ascontiguousarray(tex)), name=name)
        return Mesh(V, F, vertex_colors=torch.tensor(colour, dtype=torch.float32).expand(len(V), 3).clone(),
                    name=name)
    if kind == "vertex":
        rgb = torch.as_tensor(np.asarray(visual.vertex_colors)[:, :3], dtype=torch.float32) / 255.0
        return Mesh(V, F, vertex_colors=rgb, name=name)
    if kind == "face":  # per-face colours: give each corner its own vertex
        rgb = torch.as_tensor(np.asarray(visual.face_colors)[:, :3], dtype=torch.float32) / 255.0
        return Mesh(V[F.reshape(-1)], torch.arange(3 * len(F)).reshape(-1, 3),
                    vertex_colors=rgb.repeat_interleave(3, 0), name=name)
    return Mesh(V, F, name=name)  # no colour in the file: the default grey


def load_mesh(path, up: str = "y", units: float | None = None, radius: float = 1.0) -> list[Mesh]:
    """The triangle meshes of a file, in the project's world: z up, resting on the ground (lowest point z = 0),
    centred over the origin.

    path: str | Path  # .obj (with its .mtl and textures), .glb / .gltf, .ply, .off, .stl
    up: str           # the file's up axis: "y" (glTF's by its spec, and most OBJ / PLY exports) or "z"
    units: float|None # metres per file unit (e.g. 0.001 for millimetres); None: scale the whole so its
                      # bounding sphere has `radius` metres (how big procedural scenes are)
    returns: list of renderers.Mesh (one per geometry of a glTF scene, with its node transform applied),
             textured (per-vertex uv, texture sRGB) or vertex-coloured as the file is, lit diffuse material.
    """
    import trimesh

    p = Path(path)
    if up not in UP_AXES:
        raise DistillError(f"up: {up!r} is not one of {', '.join(UP_AXES)}; pass the file's up axis")
    if units is not None and not (math.isfinite(units) and units > 0):
        raise DistillError(f"units: {units} is not a positive number of metres per file unit (e.g. 0.001 for mm)")
    if not (math.isfinite(radius) and radius > 0):
        raise DistillError(f"radius: {radius} must be a positive number of metres")
    if not p.is_file():
        raise DistillError(f"{p}: no such mesh file; pass an .obj, .glb, .gltf or .ply file")
    if p.suffix.lower() not in MESH_FORMATS:
        raise DistillError(f"{p}: {p.suffix or 'no suffix'} is not a mesh format this reads "
                           f"({', '.join(MESH_FORMATS)})")
    try:
        loaded = trimesh.load(str(p), process=False)
    except Exception as exc:  # trimesh raises many kinds for a broken file; name the file and move on
        raise DistillError(f"{p}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    parts = loaded.dump(concatenate=False) if isinstance(loaded, trimesh.Scene) else [loaded]
    parts = [t for t in parts if isinstance(t, trimesh.Trimesh) and len(t.faces)]
    if not parts:
        raise DistillError(f"{p}: holds no triangles (points or lines only?); pass a surface mesh")
    meshes = [_convert(t, f"{p.stem}{i}" if len(parts) > 1 else p.stem) for i, t in enumerate(parts)]
    allv = torch.cat([m.vertices for m in meshes])
    if not torch.isfinite(allv).all():
        raise DistillError(f"{p}: vertex positions are not all finite; repair the file")
    R = _Y_TO_Z if up == "y" else torch.eye(3)
    allv = allv @ R.T
    lo, hi = allv.amin(0), allv.amax(0)
    shift = torch.tensor([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    if units is None:
        extent = float((allv - (lo + hi) / 2).norm(dim=-1).max())
        if extent <= 0:
            raise DistillError(f"{p}: every vertex is at one point; pass a mesh with extent")
        scale = radius / extent
    else:
        scale = units
    for m in meshes:
        m.vertices = ((m.vertices @ R.T) - shift) * scale
    return meshes


def mesh_scene(meshes: list[Mesh], seed: int = 0, ground: bool = True,
               lights: str = "mixed") -> ProceduralScene:
    """`meshes` (e.g. from load_mesh) on a textured ground, lit as procedural scenes are (the light drawn from
    `seed`), framed by their bounding sphere: orbit / varied / forward rigs work as for procedural scenes."""
    if not meshes:
        raise DistillError("meshes: empty; pass at least one mesh")
    g = torch.Generator().manual_seed(int(seed))
    allv = torch.cat([m.vertices.detach() for m in meshes])
    lo, hi = allv.amin(0), allv.amax(0)
    center = (lo + hi) / 2
    radius = float((allv - center).norm(dim=-1).max())
    parts = list(meshes)
    if ground:
        side = 6.0 * max(radius, 1e-3)
        gv, gf, guv = prim.grid_plane((side, side), (float(center[0]), float(center[1]), float(lo[2])), n=4)
        gtex = textures.checker(256, 12, (0.8, 0.78, 0.72), (0.35, 0.33, 0.3))
        parts.append(Mesh(gv, gf, uv=guv, texture=gtex, material=Material.diffuse(), name="ground"))
    return ProceduralScene(Scene(parts, draw_lights(g, lights, scale=max(radius, 1e-3) / 1.5)), center, radius,
                           int(seed), [m.name for m in meshes])
