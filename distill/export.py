"""Write reconstructions for other tools: GLB, OBJ+MTL+PNG, PLY points, COLMAP text model, nerfstudio transforms.json.

Conventions of the formats (ours are in ../shared/CONVENTIONS.md):
- OBJ stores v up from the bottom of the texture: vt = (u, 1 - v). glTF/GLB's v runs down, like ours.
- COLMAP: cam_from_world as quaternion QW QX QY QZ plus TX TY TZ (OpenCV axes, as ours); its pixel coordinates
  put the centre of the first pixel at (0.5, 0.5), so cx_colmap = cx + 0.5 (likewise cy).
- nerfstudio: `transform_matrix` is world_from_cam in OpenGL axes (x right, y up, z back): world_from_cam with
  its y and z columns negated; cx, cy in the same corner convention as COLMAP (+0.5), as distill.data writes.
Every file is written to a temporary name in its folder and renamed into place (os.replace); an existing output
is refused unless overwrite=True, and multi-file outputs check every target before writing any.
"""
from __future__ import annotations

import io
import json
import math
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

def write_glb(path, mesh: Mesh, *, overwrite: bool = False) -> Path:
    """Binary glTF with the texture embedded as PNG (or vertex colours). Returns the path."""
    import trimesh
    from trimesh.visual import ColorVisuals, TextureVisuals
    from trimesh.visual.material import PBRMaterial

    V, F, uv, vc = _mesh_arrays(mesh)
    if mesh.texture is not None:
        tex = Image.open(io.BytesIO(_png_bytes(mesh.texture)))
        mat = PBRMaterial(baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
        # trimesh keeps uv with v up (OBJ-style) and flips it when writing glTF
        visual = TextureVisuals(uv=np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), material=mat)
    elif vc is not None:
        visual = ColorVisuals(vertex_colors=(np.clip(vc, 0, 1) * 255 + 0.5).astype(np.uint8))
    else:
        visual = None
    tm = trimesh.Trimesh(V, F, visual=visual, process=False)
    return atomic_write(path, tm.export(file_type="glb"), overwrite=overwrite)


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


def write_colmap_text(folder, cameras: Camera, names: Sequence[str] | None = None, points=None, colors=None, *,
                      overwrite: bool = False) -> list[Path]:
    """COLMAP text model: cameras.txt (one PINHOLE camera per image), images.txt, points3D.txt.

    cameras: N OpenCV cameras; names: N image names; points [P, 3] world and colors [P, 3] in [0, 1] or None.
    Points carry no tracks (COLMAP accepts empty tracks) and error 0; images list no 2D points.
    """
    if not isinstance(cameras, Camera):
        raise ExportError(f"cameras: expected renderers.Camera, got {type(cameras).__name__}")
    d = Path(folder)
    targets = [d / "cameras.txt", d / "images.txt", d / "points3D.txt"]
    _check_targets(targets, overwrite)
    n = len(cameras)
    names = _names(names, n)
    K = cameras.K.detach().double().cpu().numpy()
    E = cameras.cam_from_world.detach().double().cpu().numpy()
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {n}"]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {n}, mean observations per image: 0"]
    for i in range(n):
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + 0.5, K[i, 1, 2] + 0.5
        cam_lines.append(f"{i + 1} PINHOLE {cameras.width} {cameras.height} {fx:.17g} {fy:.17g} {cx:.17g} {cy:.17g}")
        q = rotation_to_quat_wxyz(E[i, :, :3])
        t = E[i, :, 3]
        img_lines.append(f"{i + 1} {q[0]:.17g} {q[1]:.17g} {q[2]:.17g} {q[3]:.17g} "
                         f"{t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {i + 1} {names[i]}")
        img_lines.append("")
    pts_lines = ["# 3D point list with one line of data per point:",
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if points is not None:
        pts = np.asarray(torch.as_tensor(points).detach().cpu(), dtype=np.float64).reshape(-1, 3)
        cols = (np.full((len(pts), 3), 0.5) if colors is None
                else np.asarray(torch.as_tensor(colors).detach().cpu(), dtype=np.float64).reshape(-1, 3))
        if len(cols) != len(pts):
            raise ExportError(f"colors: {len(cols)} colours for {len(pts)} points; pass one per point")
        c8 = (np.clip(cols, 0, 1) * 255 + 0.5).astype(np.int64)
        pts_lines.append(f"# Number of points: {len(pts)}, mean track length: 0")
        pts_lines += [f"{j + 1} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]} 0"
                      for j, (p, c) in enumerate(zip(pts, c8))]
    else:
        pts_lines.append("# Number of points: 0, mean track length: 0")
    for path, lines in zip(targets, (cam_lines, img_lines, pts_lines)):
        atomic_write(path, ("\n".join(lines) + "\n").encode(), overwrite=overwrite)
    return targets


@dataclass(frozen=True)
class ColmapModel:
    """A COLMAP text model read back: cameras (OpenCV, pixel centres at integers), image names, camera ids,
    points [P, 3] float64 and colors [P, 3] uint8 (as stored)."""

    cameras: Camera
    names: list[str]
    camera_ids: list[int]
    points: np.ndarray
    colors: np.ndarray


def _data_lines(path: Path) -> list[str]:
    if not path.exists():
        raise ExportError(f"{path}: missing; a COLMAP text model needs cameras.txt, images.txt and points3D.txt")
    return [ln.strip() for ln in path.read_text().splitlines() if not ln.lstrip().startswith("#")]


def _one_size(read, path: Path):
    """distill.known_cameras' reader `read` at `path`, its errors as ExportError, refusing mixed image sizes."""
    from .known_cameras import CamerasError

    try:
        known = read(path)
    except CamerasError as exc:
        raise ExportError(str(exc)) from None
    if len(set(known.sizes)) > 1:
        raise ExportError(f"{path}: images of different sizes {sorted(set(known.sizes))[:2]}; this reader needs one "
                          "size")
    return known


def read_colmap_text(folder) -> ColmapModel:
    """Parse cameras.txt (PINHOLE, SIMPLE_PINHOLE, or OPENCV/RADIAL with zero distortion), images.txt, points3D.txt
    (cameras through distill.known_cameras, the one COLMAP reader).

    All images must share one width and height (renderers.Camera batches do).
    """
    from .known_cameras import _read_colmap_text

    d = Path(folder)
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        if not (d / f).exists():
            raise ExportError(f"{d / f}: missing; a COLMAP text model needs cameras.txt, images.txt and points3D.txt")
    known = _one_size(_read_colmap_text, d)
    pts, cols = [], []
    for ln in _data_lines(d / "points3D.txt"):
        if not ln:
            continue
        tok = ln.split()
        pts.append([float(x) for x in tok[1:4]])
        cols.append([int(x) for x in tok[4:7]])
    h, w = known.sizes[0]
    cams = Camera(known.K.float(), known.cam_from_world.float(), w, h)
    return ColmapModel(cams, known.names, list(known.camera_ids), np.asarray(pts, dtype=np.float64).reshape(-1, 3),
                       np.asarray(cols, dtype=np.uint8).reshape(-1, 3))


GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def write_transforms_json(path, cameras: Camera, names: Sequence[str] | None = None, *, image_dir: str = "images",
                          overwrite: bool = False) -> Path:
    """nerfstudio transforms.json (camera_model OPENCV, zero distortion, per-frame intrinsics).

    transform_matrix = world_from_cam @ diag(1, -1, -1, 1) (OpenCV → OpenGL axes); cx, cy = ours + 0.5.
    """
    if not isinstance(cameras, Camera):
        raise ExportError(f"cameras: expected renderers.Camera, got {type(cameras).__name__}")
    names = _names(names, len(cameras))
    K = cameras.K.detach().double().cpu().numpy()
    c2w = cameras.world_from_cam.detach().double().cpu().numpy() @ GL_FROM_CV
    frames = [{"file_path": f"{image_dir}/{names[i]}" if image_dir else names[i],
               "transform_matrix": c2w[i].tolist(), "fl_x": K[i, 0, 0], "fl_y": K[i, 1, 1],
               "cx": K[i, 0, 2] + 0.5, "cy": K[i, 1, 2] + 0.5} for i in range(len(cameras))]
    doc = {"camera_model": "OPENCV", "w": cameras.width, "h": cameras.height,
           "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    return atomic_write(path, json.dumps(doc, indent=1).encode(), overwrite=overwrite)


def read_transforms_json(path) -> tuple[Camera, list[str]]:
    """Cameras (OpenCV) and file paths of a transforms.json written by `write_transforms_json` (or nerfstudio), all
    of one image size (through distill.known_cameras, the one transforms.json camera reader)."""
    from .known_cameras import _read_transforms

    p = Path(path)
    if not p.exists():
        raise ExportError(f"{p}: missing; pass a transforms.json")
    known = _one_size(_read_transforms, p)
    h, w = known.sizes[0]
    cams = Camera(known.K.float(), known.cam_from_world.float(), w, h)
    return cams, list(known.names)
