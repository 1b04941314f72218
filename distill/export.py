"""Write reconstructions for other tools: GLB, OBJ+MTL+PNG, PLY points, COLMAP model, nerfstudio transforms.json, MP4.

Conventions of the formats (ours are in ../shared/CONVENTIONS.md):
- glTF: +Y up, +Z front, lengths in metres. Meshes are rotated from their world (`up`: Z_UP for datasets, as
  Blender; up_from_cameras for a prediction in the first camera's frame) into those axes, with vertex normals;
  textures and colours baked from photos already hold the light, so the material is KHR_materials_unlit.
  VGGT's predictions have no metric scale: their GLB is in VGGT's canonical units.
- OBJ stores v up from the bottom of the texture: vt = (u, 1 - v). glTF/GLB's v runs down, like ours.
- COLMAP (written by pycolmap, text and binary): cam_from_world as quaternion QW QX QY QZ plus TX TY TZ (OpenCV
  axes, as ours); its pixel coordinates put the centre of the first pixel at (0.5, 0.5), so cx_colmap = cx + 0.5
  (likewise cy). Tracks come from the depth maps: a point is observed by every view whose depth sees it.
- nerfstudio: `transform_matrix` is world_from_cam in OpenGL axes (x right, y up, z back): world_from_cam with
  its y and z columns negated; cx, cy in the same corner convention as COLMAP (+0.5), as distill.data writes;
  file_path relative to the transforms file.
Every file is written to a temporary name in its folder and renamed into place (os.replace); an existing output
is refused unless overwrite=True, and multi-file outputs check every target before writing any.
"""
from __future__ import annotations

import io
import json
import math
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image

from renderers import Camera, Mesh

from . import fsio
from .errors import DistillError


class ExportError(DistillError):
    """An output that cannot be written (exists without overwrite, bad inputs) or a file that cannot be read back."""


# ----------------------------------------------------------------------------- files

def _check_targets(paths: Sequence[Path], overwrite: bool) -> None:
    """Refuse, before any work, a target that exists without `overwrite` or is a folder, and a file where a
    target's folder goes (`out/colmap` a file: its mkdir would fail with a bare EEXIST after the compute)."""
    for p in paths:
        base = p.parent
        while not base.exists() and base != base.parent:
            base = base.parent
        if not base.is_dir():
            raise ExportError(f"{base}: is a file, where the folder {p.parent} for {p.name} goes; move it away "
                              "or choose another output")
    for p in paths:
        if p.exists() and not overwrite:
            raise ExportError(f"{p}: exists; pass overwrite=True (--overwrite) to replace it or choose another output")
        if p.exists() and p.is_dir():
            raise ExportError(f"{p}: is a folder; choose a file name")


def atomic_write(path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write `data` to a temporary file next to `path` and rename it into place (distill.fsio.atomic_write: the
    umask's mode, fsync)."""
    p = Path(path)
    _check_targets([p], overwrite)
    return fsio.atomic_write(p, data)


def _png_bytes(img: torch.Tensor) -> bytes:
    buf = io.BytesIO()
    Image.fromarray((img.detach().cpu().float().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def _mesh_arrays(mesh: Mesh):
    if not isinstance(mesh, Mesh):
        raise ExportError(f"mesh: expected renderers.Mesh, got {type(mesh).__name__}")
    if mesh.num_faces == 0:
        raise ExportError(f"{mesh.name}: the mesh has no faces; nothing to export")
    V = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    F = mesh.faces.cpu().numpy().astype(np.int64)
    uv = mesh.uv.detach().cpu().numpy().astype(np.float32) if mesh.uv is not None else None
    vc = mesh.vertex_colors.detach().cpu().numpy().astype(np.float32) if mesh.vertex_colors is not None else None
    return V, F, uv, vc


# ----------------------------------------------------------------------------- meshes

Z_UP = (0.0, 0.0, 1.0)  # the world's up in distill's datasets and procedural scenes (ground z = 0), as Blender


def gltf_from_world(up=Z_UP) -> np.ndarray:
    """[3, 3] rotation taking a world whose up direction is `up` [3] into glTF's axes (+Y up, +Z front).

    glTF's X is the world's x made horizontal (orthogonal to up), Z = X × Y; a z-up world maps (x, y, z) → (x, z, -y)
    (what Blender's exporter does), and a first camera's OpenCV frame with up ≈ -y looks along glTF's -Z."""
    y = np.asarray(up, dtype=np.float64).reshape(3)
    if not np.isfinite(y).all() or np.linalg.norm(y) < 1e-9:
        raise ExportError(f"up: {y.tolist()} is not a direction; pass a non-zero finite [3] vector")
    y = y / np.linalg.norm(y)
    x = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, -1.0])
    x = x - (x @ y) * y
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)])


def up_from_cameras(cameras: Camera) -> np.ndarray:
    """[3] the world's up direction estimated from cameras held level: the direction orthogonal to every camera's
    x axis (smallest singular vector), signed like the cameras' mean up (-y); when the x axes are nearly parallel
    (spread under about 10 degrees, or a single camera) the mean up made orthogonal to the mean x axis."""
    R = cameras.cam_from_world[..., :3].detach().double().cpu().numpy().reshape(-1, 3, 3)
    xs, mean_up = R[:, 0], -R[:, 1].mean(0)
    _, s, vh = np.linalg.svd(xs)
    if len(xs) >= 2 and s[1] > 0.1 * s[0]:
        up = vh[2]
    else:
        mx = xs.mean(0) / np.linalg.norm(xs.mean(0))
        up = mean_up - (mean_up @ mx) * mx
    if up @ mean_up < 0:
        up = -up
    return up / np.linalg.norm(up)


def gltf_view(view: dict, up=Z_UP) -> dict:
    """A report viewer's initial camera (eye, target: points; up: a direction, in the mesh's world) in the axes
    write_glb(..., up=up) writes."""
    R = gltf_from_world(up)
    return {k: (R @ np.asarray(v, dtype=np.float64)).tolist() if k in ("eye", "target", "up") else v
            for k, v in view.items()}


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """[V, 3] unit area-weighted normals of counter-clockwise faces; +Y for a vertex no face with area touches."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]).astype(np.float64)
    n = np.zeros((len(V), 3))
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-20, n / np.maximum(length, 1e-300), [0.0, 1.0, 0.0]).astype(np.float32)


def _glb(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(blob), b"BIN\0") + blob)


def glb_bytes(mesh: Mesh, up=Z_UP, unlit: bool = True) -> bytes:
    """Binary glTF 2.0 of `mesh` in glTF's axes (+Y up; lengths in the mesh's units, metres for distill's
    datasets): positions, normals, uv (v down, as ours) with the texture embedded as PNG, or vertex colours.
    unlit: mark the material KHR_materials_unlit (textures baked from photos already hold the lighting)."""
    V, F, uv, vc = _mesh_arrays(mesh)
    V = (V.astype(np.float64) @ gltf_from_world(up).T).astype(np.float32)
    chunks: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []

    def add_view(data: bytes, target: int | None) -> int:
        offset = sum(len(c) for c in chunks)
        chunks.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
                     | ({"target": target} if target else {}))
        return len(views) - 1

    def add_accessor(a: np.ndarray, kind: str, component: int, target: int, **extra) -> int:
        accessors.append({"bufferView": add_view(a.tobytes(), target), "componentType": component,
                          "count": len(a), "type": kind} | extra)
        return len(accessors) - 1

    FLOAT, UINT, VERTICES, INDICES = 5126, 5125, 34962, 34963
    attributes = {"POSITION": add_accessor(V, "VEC3", FLOAT, VERTICES, min=V.min(0).tolist(), max=V.max(0).tolist()),
                  "NORMAL": add_accessor(vertex_normals(V, F), "VEC3", FLOAT, VERTICES)}
    pbr: dict = {"metallicFactor": 0.0, "roughnessFactor": 1.0}
    doc: dict = {"asset": {"version": "2.0", "generator": "vggt-distill"}}
    if mesh.texture is not None:
        if uv is None:
            raise ExportError(f"{mesh.name}: a texture without uv; bake the mesh (distill.bake) before exporting")
        attributes["TEXCOORD_0"] = add_accessor(np.ascontiguousarray(uv, dtype=np.float32), "VEC2", FLOAT, VERTICES)
        doc |= {"images": [{"bufferView": add_view(_png_bytes(mesh.texture), None), "mimeType": "image/png"}],
                "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
                "textures": [{"source": 0, "sampler": 0}]}
        pbr["baseColorTexture"] = {"index": 0}
    elif vc is not None:
        attributes["COLOR_0"] = add_accessor(np.clip(vc, 0, 1).astype(np.float32), "VEC3", FLOAT, VERTICES)
    indices = add_accessor(F.astype(np.uint32).reshape(-1), "SCALAR", UINT, INDICES)
    material: dict = {"name": "baked", "pbrMetallicRoughness": pbr, "doubleSided": True}
    if unlit:
        material["extensions"] = {"KHR_materials_unlit": {}}
        doc["extensionsUsed"] = ["KHR_materials_unlit"]
    blob = b"".join(chunks)
    doc |= {"scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": mesh.name}],
            "meshes": [{"name": mesh.name, "primitives": [{"attributes": attributes, "indices": indices,
                                                            "material": 0, "mode": 4}]}],
            "materials": [material], "accessors": accessors, "bufferViews": views,
            "buffers": [{"byteLength": len(blob)}]}
    return _glb(doc, blob)


def write_glb(path, mesh: Mesh, *, up=Z_UP, unlit: bool = True, overwrite: bool = False) -> Path:
    """Binary glTF (glb_bytes) of `mesh`, whose world has `up` as its up direction [3] (Z_UP for datasets; for a
    prediction in the first camera's frame, up_from_cameras of its cameras). Returns the path."""
    return atomic_write(path, glb_bytes(mesh, up, unlit), overwrite=overwrite)


def write_obj(path, mesh: Mesh, *, overwrite: bool = False) -> list[Path]:
    """OBJ + MTL (+ PNG texture) side by side: `name.obj`, `name.mtl`, `name.png`. Returns the paths written.

    vt is written v-up (1 - v); vertex colours, without a texture, go on the `v` lines (x y z r g b).
    """
    p = Path(path)
    if p.suffix.lower() != ".obj":
        raise ExportError(f"{p}: an OBJ path must end in .obj")
    V, F, uv, vc = _mesh_arrays(mesh)
    mtl, png = p.with_suffix(".mtl"), p.with_suffix(".png")
    targets = [p, mtl] + ([png] if mesh.texture is not None else [])
    _check_targets(targets, overwrite)
    lines = [f"# {mesh.name}: {len(V)} vertices, {len(F)} faces (vggt-distill)", f"mtllib {mtl.name}",
             "usemtl material0"]
    if vc is not None and mesh.texture is None:
        lines += [f"v {x:.7g} {y:.7g} {z:.7g} {r:.5g} {g:.5g} {b:.5g}" for (x, y, z), (r, g, b) in zip(V, vc)]
    else:
        lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in V]
    if uv is not None:
        lines += [f"vt {u:.7g} {1.0 - v:.7g}" for u, v in uv]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in F + 1]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in F + 1]
    mat = ["newmtl material0", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1"]
    if mesh.texture is not None:
        mat.append(f"map_Kd {png.name}")
        atomic_write(png, _png_bytes(mesh.texture), overwrite=overwrite)
    atomic_write(mtl, ("\n".join(mat) + "\n").encode(), overwrite=overwrite)
    atomic_write(p, ("\n".join(lines) + "\n").encode(), overwrite=overwrite)
    return targets


# ----------------------------------------------------------------------------- points

def write_ply_points(path, points, colors=None, confidence=None, *, overwrite: bool = False) -> Path:
    """Binary little-endian PLY: x y z float, red green blue uchar, confidence float.

    points [P, 3]; colors [P, 3] sRGB in [0, 1] or None; confidence [P] or None.
    """
    pts = np.asarray(torch.as_tensor(points).detach().cpu(), dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ExportError(f"points: expected a non-empty [P, 3] array, got shape {list(pts.shape)}")
    P = len(pts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = None
    if colors is not None:
        cols = np.asarray(torch.as_tensor(colors).detach().cpu(), dtype=np.float32)
        if cols.shape != (P, 3):
            raise ExportError(f"colors: expected [{P}, 3], got {list(cols.shape)}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    conf = None
    if confidence is not None:
        conf = np.asarray(torch.as_tensor(confidence).detach().cpu(), dtype=np.float32).reshape(-1)
        if conf.shape != (P,):
            raise ExportError(f"confidence: expected [{P}], got {list(conf.shape)}")
        fields.append(("confidence", "<f4"))
    rec = np.empty(P, dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if cols is not None:
        c8 = (np.clip(cols, 0, 1) * 255 + 0.5).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c8[:, 0], c8[:, 1], c8[:, 2]
    if conf is not None:
        rec["confidence"] = conf
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment vggt-distill point cloud", f"element vertex {P}"]
    header += [f"property {ply_type[t]} {n}" for n, t in fields] + ["end_header"]
    return atomic_write(path, ("\n".join(header) + "\n").encode() + rec.tobytes(), overwrite=overwrite)


def points_from_source(source, max_points: int = 200_000, seed: int = 0, min_confidence: float = 0.0):
    """GeometrySource → (points [P, 3], colors [P, 3], confidence [P]): valid pixels, a seeded random subset."""
    valid = source.valid & (source.confidence >= min_confidence)
    if not valid.any():
        raise ExportError(f"source: no valid point reaches confidence {min_confidence}; lower min_confidence")
    pts, cols, conf = source.points[valid], source.images[valid], source.confidence[valid]
    if pts.shape[0] > max_points:
        sel = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(seed))[:max_points]
        pts, cols, conf = pts[sel], cols[sel], conf[sel]
    return pts, cols, conf


# ----------------------------------------------------------------------------- cameras

def rotation_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """R [3, 3] → unit quaternion [4] (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 1e-300))
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 1e-300))
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 1e-300))
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_wxyz_to_rotation(q) -> np.ndarray:
    """(w, x, y, z) → R [3, 3] (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _names(names, n: int) -> list[str]:
    names = [f"{i:04d}.png" for i in range(n)] if names is None else [str(x) for x in names]
    if len(names) != n:
        raise ExportError(f"names: {len(names)} image names for {n} cameras; pass one per camera")
    if any(not x or any(c.isspace() for c in x) for x in names):
        raise ExportError("names: image names must be non-empty and contain no whitespace (COLMAP splits on it)")
    return names


COLMAP_FILES = tuple(f"{n}.{e}" for e in ("txt", "bin") for n in ("cameras", "images", "points3D", "rigs", "frames"))


def depth_tracks(points, cameras: Camera, depths, tolerance: float = 0.01) -> list[tuple[np.ndarray, np.ndarray]]:
    """Which views see each point: per view (point indices [k], pixels [k, 2] in our convention) for the points
    [P, 3] that project inside the view in front of it and whose depth there agrees with the view's depth map
    depths [N, H, W] (nearest pixel, |z - depth| <= tolerance * depth; 0 = no depth)."""
    pts = torch.as_tensor(points).detach().double().cpu().reshape(-1, 3)
    D = torch.as_tensor(depths).detach().float().cpu()
    n, H, W = len(cameras), cameras.height, cameras.width
    if D.shape != (n, H, W):
        raise ExportError(f"depths: expected [{n}, {H}, {W}] (one depth map per camera), got {list(D.shape)}")
    K = cameras.K.detach().double().cpu().expand(n, 3, 3)
    E = cameras.cam_from_world.detach().double().cpu().expand(n, 3, 4)
    out = []
    for i in range(n):
        c = pts @ E[i, :, :3].T + E[i, :, 3]
        z = c[:, 2]
        uv = (c @ K[i].T)[:, :2] / z.clamp_min(1e-12)[:, None]
        col, row = uv[:, 0].round().long(), uv[:, 1].round().long()
        inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        d = torch.zeros_like(z)
        d[inside] = D[i, row[inside], col[inside]].double()
        seen = inside & (d > 0) & ((z - d).abs() <= tolerance * d)
        idx = torch.nonzero(seen).reshape(-1)
        out.append((idx.numpy(), uv[idx].numpy()))
    return out


def write_colmap(folder, cameras: Camera, names: Sequence[str] | None = None, points=None, colors=None, depths=None,
                 *, tolerance: float = 0.01, overwrite: bool = False) -> list[Path]:
    """COLMAP model through pycolmap, as text and binary side by side (COLMAP_FILES): one PINHOLE camera per image.

    cameras: N OpenCV cameras; names: N image names; points [P, 3] world and colors [P, 3] in [0, 1] or None;
    depths [N, H, W] or None: each point's track lists the views whose depth map sees it (depth_tracks) with the 2D
    point at its projection (reprojection error 0 by construction); without depths the tracks are empty.
    """
    import pycolmap

    if not isinstance(cameras, Camera):
        raise ExportError(f"cameras: expected renderers.Camera, got {type(cameras).__name__}")
    d = Path(folder)
    targets = [d / f for f in COLMAP_FILES]
    _check_targets(targets, overwrite)
    n = len(cameras)
    names = _names(names, n)
    K = cameras.K.detach().double().cpu().expand(n, 3, 3).numpy()
    E = cameras.cam_from_world.detach().double().cpu().expand(n, 3, 4).numpy()
    pts = np.zeros((0, 3))
    if points is not None:
        pts = np.asarray(torch.as_tensor(points).detach().cpu(), dtype=np.float64).reshape(-1, 3)
    cols = (np.full((len(pts), 3), 0.5) if colors is None
            else np.asarray(torch.as_tensor(colors).detach().cpu(), dtype=np.float64).reshape(-1, 3))
    if len(cols) != len(pts):
        raise ExportError(f"colors: {len(cols)} colours for {len(pts)} points; pass one per point")
    seen = depth_tracks(pts, cameras, depths, tolerance) if depths is not None and len(pts) else \
        [(np.zeros(0, np.int64), np.zeros((0, 2)))] * n
    rec = pycolmap.Reconstruction()
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(pts))]
    for i in range(n):
        cx, cy = K[i, 0, 2] + 0.5, K[i, 1, 2] + 0.5  # COLMAP: the first pixel's centre at (0.5, 0.5)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=i + 1, model="PINHOLE", width=cameras.width,
                                                        height=cameras.height, params=[K[i, 0, 0], K[i, 1, 1], cx, cy]))
        idx, uv = seen[i]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=names[i], keypoints=uv + 0.5, camera_id=i + 1,
                                                        image_id=i + 1), pycolmap.Rigid3d(E[i]))
        for k, j in enumerate(idx.tolist()):
            tracks[j].append((i + 1, k))
    c8 = (np.clip(cols, 0, 1) * 255 + 0.5).astype(np.uint8)
    for p, c, tr in zip(pts, c8, tracks):
        track = pycolmap.Track()
        for image_id, k in tr:
            track.add_element(image_id, k)
        rec.add_point3D(p, track, c)
    rec.update_point_3d_errors()
    d.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=fsio.tmp_prefix(d / "colmap"), dir=d))  # swept if a run is killed here
    try:
        rec.write_text(str(tmp))
        rec.write_binary(str(tmp))
        for t in targets:
            os.chmod(tmp / t.name, fsio.file_mode())  # the umask's mode, as every other output
            os.replace(tmp / t.name, t)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return targets


@dataclass(frozen=True)
class ColmapModel:
    """A COLMAP model read back: cameras (OpenCV, pixel centres at integers), image names, camera ids,
    points [P, 3] float64, colors [P, 3] uint8 (as stored) and tracks (per point, the indices of the images that
    observe it, [L] int64)."""

    cameras: Camera
    names: list[str]
    camera_ids: list[int]
    points: np.ndarray
    colors: np.ndarray
    tracks: list[np.ndarray]


@dataclass(frozen=True)
class ColmapViews:
    """The images of a COLMAP model in image-id order: names, camera ids, K [N, 3, 3] float64 (OpenCV, pixel
    centres at integers), cam_from_world [N, 3, 4] float64 and sizes [(height, width)] (each image its own)."""

    names: list[str]
    camera_ids: list[int]
    K: np.ndarray
    cam_from_world: np.ndarray
    sizes: list[tuple[int, int]]


def _read_reconstruction(d: Path):
    """pycolmap's Reconstruction of the model in folder `d` (binary, else text), its files checked before and after
    the read (distill.colmap_files: truncated files, non-unit or non-finite quaternions, unsupported cameras, focal
    lengths that are not positive; each refused naming the file, the line of a text model and the image or
    camera). A model without points3D is read as one without points, as COLMAP's own empty points3D file would
    give: cameras need only cameras and images, and models made by hand or by a capture rig often have no
    points."""
    import pycolmap

    from . import colmap_files

    ext = next((e for e in ("bin", "txt") if (d / f"cameras.{e}").is_file() and (d / f"images.{e}").is_file()), None)
    if ext is None:
        raise ExportError(f"{d}: no COLMAP model (cameras and images .bin or .txt); pass the folder that holds it")
    lines = colmap_files.scan(d, ext)
    with tempfile.TemporaryDirectory(prefix="distill-colmap-") as tmp:
        src = d
        if not (d / f"points3D.{ext}").is_file():
            src = Path(tmp)
            for f in d.glob(f"*.{ext}"):
                os.symlink(f.resolve(), src / f.name)
            (src / f"points3D.{ext}").write_bytes(struct.pack("<Q", 0) if ext == "bin" else b"")
        try:
            rec = pycolmap.Reconstruction(str(src))
        except Exception as exc:  # noqa: BLE001 - pycolmap raises RuntimeError / ValueError for bad files
            raise ExportError(f"{d}: unreadable COLMAP model ({str(exc).strip()[:120]}): one of its .{ext} files "
                              f"is truncated or corrupt; {colmap_files.reexport(ext)}") from None
    colmap_files.check_model(rec, d, ext, lines)
    return rec


def _views(rec, d: Path) -> ColmapViews:
    """The images of a Reconstruction checked by distill.colmap_files.check_model."""
    from .colmap_files import UNDISTORTED

    ids = sorted(rec.images)
    if not ids:
        raise ExportError(f"{d}: the COLMAP model holds no images")
    Ks, Es, sizes = [], [], []
    for i in ids:
        im = rec.images[i]
        cam = rec.cameras[im.camera_id]
        fx, fy, cx, cy = np.asarray(cam.params, dtype=np.float64)[list(UNDISTORTED[cam.model.name][0])]
        Ks.append([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        pose = im.cam_from_world()  # a unit quaternion within colmap_files.QUAT_TOLERANCE: normalised here
        x, y, z, w = pose.rotation.quat
        Es.append(np.concatenate([quat_wxyz_to_rotation([w, x, y, z]), np.asarray(pose.translation)[:, None]], 1))
        sizes.append((int(cam.height), int(cam.width)))
    return ColmapViews([rec.images[i].name for i in ids], [int(rec.images[i].camera_id) for i in ids],
                       np.asarray(Ks, dtype=np.float64), np.asarray(Es, dtype=np.float64), sizes)


def read_colmap_views(folder) -> ColmapViews:
    """The images (cameras, names, sizes) of a COLMAP model, binary or text (pycolmap), of any sizes."""
    d = Path(folder)
    return _views(_read_reconstruction(d), d)


def read_colmap(folder) -> ColmapModel:
    """Read a COLMAP model (binary or text; pycolmap) of cameras without distortion and of one image size, with
    its points and tracks."""
    d = Path(folder)
    rec = _read_reconstruction(d)
    v = _views(rec, d)
    if len(set(v.sizes)) > 1:
        raise ExportError(f"{d}: images of different sizes {sorted(set(v.sizes))[:2]}; this reader needs one size")
    h, w = v.sizes[0]
    row = {i: k for k, i in enumerate(sorted(rec.images))}
    pids = sorted(rec.points3D)
    pts = [rec.points3D[p] for p in pids]
    cams = Camera(torch.tensor(v.K, dtype=torch.float32), torch.tensor(v.cam_from_world, dtype=torch.float32), w, h)
    return ColmapModel(cams, v.names, v.camera_ids,
                       np.asarray([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3),
                       np.asarray([p.color for p in pts], dtype=np.uint8).reshape(-1, 3),
                       [np.asarray([row[e.image_id] for e in p.track.elements], dtype=np.int64) for p in pts])


def _one_size(read, path: Path):
    """distill.known_cameras' reader `read` at `path`, its errors (the transforms.json validation's included) as
    ExportError, refusing mixed image sizes."""
    try:
        known = read(path)
    except DistillError as exc:
        raise ExportError(str(exc)) from None
    if len(set(known.sizes)) > 1:
        raise ExportError(f"{path}: images of different sizes {sorted(set(known.sizes))[:2]}; this reader needs one "
                          "size")
    return known


def write_transforms_json(path, cameras: Camera, names: Sequence[str] | None = None, *, image_dir="images",
                          overwrite: bool = False) -> Path:
    """nerfstudio transforms.json (distill.data.transforms_json: camera_model OPENCV, zero distortion, per-frame
    intrinsics, transform_matrix in OpenGL axes, cx, cy = ours + 0.5).

    image_dir: the images' folder, relative to the transforms file or absolute; file_path entries are always
    written relative to the transforms file (where nerfstudio and distill.data look them up).
    """
    from .data.transforms_json import dumps, transforms_document

    if not isinstance(cameras, Camera):
        raise ExportError(f"cameras: expected renderers.Camera, got {type(cameras).__name__}")
    names = _names(names, len(cameras))
    doc = transforms_document(cameras, [Path(image_dir) / n for n in names], folder=Path(path).parent)
    return atomic_write(path, dumps(doc).encode(), overwrite=overwrite)


def read_transforms_json(path) -> tuple[Camera, list[str]]:
    """Cameras (OpenCV) and file paths of a transforms.json written by `write_transforms_json` (or nerfstudio), all
    of one image size (distill.data.transforms_json's reader, through distill.known_cameras)."""
    from .known_cameras import _read_transforms

    p = Path(path)
    if not p.exists():
        raise ExportError(f"{p}: missing; pass a transforms.json")
    known = _one_size(_read_transforms, p)
    h, w = known.sizes[0]
    cams = Camera(known.K.float(), known.cam_from_world.float(), w, h)
    return cams, list(known.names)


# ----------------------------------------------------------------------------- video

def write_mp4(path, frames: Sequence[torch.Tensor], fps: float = 10.0, *, overwrite: bool = False) -> Path:
    """H.264 MP4 (yuv420p, plays in browsers) of frames [H, W, 3] in [0, 1] through imageio-ffmpeg's bundled ffmpeg;
    an odd width or height is padded by repeating the last column or row (the codec needs even sizes)."""
    import imageio_ffmpeg

    p = Path(path)
    _check_targets([p], overwrite)
    if not len(frames):
        raise ExportError(f"{p}: no frames to write; pass at least one")
    H, W = frames[0].shape[:2]
    pad = ((0, H % 2), (0, W % 2), (0, 0))

    def encode(tmp: Path) -> None:
        writer = imageio_ffmpeg.write_frames(str(tmp), (W + W % 2, H + H % 2), fps=fps, codec="libx264", quality=8,
                                             pix_fmt_out="yuv420p", macro_block_size=1, ffmpeg_log_level="error",
                                             output_params=["-f", "mp4"])  # the temporary name has no .mp4
        writer.send(None)
        for f in frames:
            img = (f.detach().cpu().float().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            writer.send(np.ascontiguousarray(np.pad(img, pad, mode="edge")))
        writer.close()

    fsio.atomic_write(p, encode, overwrite=True)
    return p
