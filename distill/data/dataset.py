"""Rendered datasets on disk: nerfstudio-style `transforms.json` with PNG images, float32 depth and masks.

Camera conversion (written once here): our cameras are OpenCV (x right, y down, z forward, pixel centres at
integer coordinates). nerfstudio and Blender store `transform_matrix` = world_from_cam in OpenGL axes
(x right, y up, z backward), so world_from_cam_gl = world_from_cam_cv @ diag(1, -1, -1, 1), and their
principal point is in pixel-corner coordinates (centre of the first pixel at 0.5): cx_ns = cx_cv + 0.5.
Depth is z-depth (0 = no hit), written twice: `depth_file_path` a 16-bit PNG in millimetres, as nerfstudio reads
it (its depth_unit_scale_factor defaults to 1e-3), and the exact float32 `.npy` under `vggt_distill_depth_path`,
which load_dataset prefers; masks are 8-bit PNG (255 = hit).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from renderers import Camera

from ..errors import DistillError
from ..fsio import atomic_folder, is_ours, regular_file
from .images import as_float, open_image

GL_FROM_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
DEPTH_PNG_SCALE = 1e-3                        # metres per unit of a 16-bit depth PNG (millimetres), as nerfstudio
EXACT_DEPTH_KEY = "vggt_distill_depth_path"   # a frame's float32 .npy depth in scene units
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass
class Dataset:
    """Images [N, H, W, 3] sRGB in [0, 1], cameras (N, OpenCV), optional depth [N, H, W] and mask [N, H, W]."""

    images: torch.Tensor
    cameras: Camera
    depths: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    names: list[str] | None = None
    root: Path | None = None

    def __len__(self) -> int:
        return self.images.shape[0]


def add_allow_outside(p) -> None:
    """The flag that lets a dataset's transforms.json name files outside its folder (argparse)."""
    p.add_argument("--allow-outside-dataset", dest="allow_outside", action="store_true",
                   help="read files a transforms.json names outside the dataset's folder (refused by default)")


def write_scene_dataset(out_dir, images: torch.Tensor, cameras: Camera, depths: torch.Tensor | None = None,
                        masks: torch.Tensor | None = None, meta: dict | None = None,
                        overwrite: bool = False) -> Path:
    """Write one scene: images [N, H, W, 3], depths [N, H, W], masks [N, H, W] bool. Atomic: the folder
    appears complete or not at all."""
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass overwrite=True (--overwrite) to replace it")
    if out.exists() and not is_ours(out):
        raise DistillError(f"{out}: exists and was not written by distill; --overwrite replaces only distill's own "
                           "scene folders: move it away or choose another --out")
    n = images.shape[0]
    if len(cameras) != n:
        raise DistillError(f"cameras: {len(cameras)} cameras for {n} images")
    with atomic_folder(out) as tmp:
        for sub in ("images", "depth", "masks"):
            (tmp / sub).mkdir()
        frames = []
        world_from_cam = cameras.world_from_cam.detach()
        for i in range(n):
            name = f"{i:04d}"
            img = (images[i].detach().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            Image.fromarray(img).save(tmp / "images" / f"{name}.png")
            frame = {"file_path": f"images/{name}.png",
                     "transform_matrix": (world_from_cam[i] @ GL_FROM_CV).tolist()}
            K = cameras.K[i].detach()
            frame.update(fl_x=float(K[0, 0]), fl_y=float(K[1, 1]), cx=float(K[0, 2]) + 0.5, cy=float(K[1, 2]) + 0.5)
            if depths is not None:
                frame.update(_write_depth(tmp / "depth", name, depths[i]))
            if masks is not None:
                Image.fromarray(masks[i].detach().numpy().astype(np.uint8) * 255).save(tmp / "masks" / f"{name}.png")
                frame["mask_path"] = f"masks/{name}.png"
            frames.append(frame)
        doc = {"camera_model": "OPENCV", "w": cameras.width, "h": cameras.height,
               "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames,
               "vggt_distill": meta or {}}
        if depths is not None:
            doc["depth_unit_scale_factor"] = DEPTH_PNG_SCALE
        (tmp / "transforms.json").write_text(json.dumps(doc, indent=1))
    return out


def _write_depth(folder: Path, name: str, depth: torch.Tensor) -> dict:
    """One depth map [H, W] (scene units, metres for distill's scenes) as the frame entries that point at it:
    depth_file_path, a 16-bit PNG in millimetres (what nerfstudio reads with its default depth_unit_scale_factor
    1e-3; 0 beyond 65.535 m), and EXACT_DEPTH_KEY, the float32 .npy that distill.data reads."""
    d = depth.detach().cpu().numpy().astype(np.float32)
    mm = np.round(d.astype(np.float64) / DEPTH_PNG_SCALE)
    Image.fromarray(np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)).save(folder / f"{name}.png")
    np.save(folder / f"{name}.npy", d)
    return {"depth_file_path": f"depth/{name}.png", EXACT_DEPTH_KEY: f"depth/{name}.npy"}


def _inside(root: Path, rel, tf: Path, where: str, key: str, allow_outside: bool) -> Path:
    """root / rel, refused when it leaves the dataset's folder (resolved, links followed) unless allow_outside."""
    p = root / str(rel)
    if not allow_outside:
        r = root.resolve()
        q = p.resolve()
        if q != r and r not in q.parents:
            raise DistillError(f"{tf}: {where} {key} {str(rel)!r} points outside the dataset folder {root}; move the "
                               "file into it, or pass --allow-outside-dataset (data.allow_outside=true) to trust it")
    return p


def _resolve(p: Path) -> Path:
    if p.suffix == "" and not p.exists():
        for ext in (".png", ".jpg", ".jpeg"):
            if p.with_suffix(ext).exists():
                return p.with_suffix(ext)
    return p


def _number(v, tf: Path, where: str, key: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise DistillError(f"{tf}: {where} {key}={v!r} is not a finite{' positive' if positive else ''} number; "
                           "fix the value")
    return float(v)


def _read_depth(path: Path, size: tuple[int, int], tf: Path, where: str, key: str, scale) -> torch.Tensor:
    """A z-depth map [H, W] of the image's size (NaN / inf are kept: they mark no depth downstream).

    EXACT_DEPTH_KEY's .npy is taken as stored (scene units). depth_file_path is multiplied by the file's
    depth_unit_scale_factor (`scale`), which defaults to 1e-3 for an image (nerfstudio's millimetres) and to 1 for
    a .npy (the scene units earlier datasets hold; nerfstudio would assume millimetres there too)."""
    regular_file(path, "depth map listed in transforms.json")
    npy = path.suffix.lower() == ".npy"
    try:
        if npy:
            d = np.load(path, allow_pickle=False)
        else:
            with Image.open(path) as im:
                d = np.asarray(im)
    except (ValueError, OSError, EOFError) as exc:  # PIL.UnidentifiedImageError is an OSError
        raise DistillError(f"{tf}: {where} {key} {path.name} is not a readable depth map "
                           f"({type(exc).__name__}); re-render the dataset") from None
    if d.shape != size or not np.issubdtype(d.dtype, np.number):
        raise DistillError(f"{tf}: {where} {key} {path.name} has shape {list(d.shape)} ({d.dtype}), the "
                           f"image {size[1]}x{size[0]}; give one numeric [H, W] depth map per image")
    if key == EXACT_DEPTH_KEY:
        return torch.from_numpy(d.astype(np.float32))
    if scale is None:
        scale = 1.0 if npy else DEPTH_PNG_SCALE
    return torch.from_numpy((d.astype(np.float64) * float(scale)).astype(np.float32))


def _check_frame(fr, i: int, doc: dict, tf: Path) -> str:
    """Validate one frame's entries (types, shapes, finiteness); returns the frame's name for messages."""
    if not isinstance(fr, dict):
        raise DistillError(f"{tf}: frame {i} is a {type(fr).__name__}, not an object with file_path and "
                           "transform_matrix")
    where = f"frame {i}"
    if not isinstance(fr.get("file_path"), str) or not fr["file_path"]:
        raise DistillError(f"{tf}: {where} has no 'file_path' (a string); add the image's path")
    where = f"frame {i} ({fr['file_path']})"
    m = fr.get("transform_matrix")
    if m is None:
        raise DistillError(f"{tf}: {where} has no 'transform_matrix'; add its 4x4 camera-to-world matrix")
    rows = m if isinstance(m, list) and all(isinstance(r, list) for r in m) else None
    if rows is None or len(rows) not in (3, 4) or any(len(r) != 4 for r in rows):
        shape = [len(m)] + ([len(m[0])] if m and isinstance(m[0], list) else []) if isinstance(m, list) else "?"
        raise DistillError(f"{tf}: {where} 'transform_matrix' has shape {shape}; it must be 4x4 (or 3x4)")
    for r in rows:
        for v in r:
            _number(v, tf, where, "transform_matrix entry")
    get = lambda k: fr.get(k, doc.get(k))  # noqa: E731 - per-frame value overrides the global one
    if get("fl_x") is not None:
        _number(get("fl_x"), tf, where, "fl_x", positive=True)
        for k in ("fl_y",):
            if get(k) is not None:
                _number(get(k), tf, where, k, positive=True)
        for k in ("cx", "cy"):
            if get(k) is not None:
                _number(get(k), tf, where, k)
    elif get("camera_angle_x") is not None:
        a = _number(get("camera_angle_x"), tf, where, "camera_angle_x", positive=True)
        if a >= math.pi:
            raise DistillError(f"{tf}: {where} camera_angle_x={a} is not below pi radians; it is in radians")
    else:
        raise DistillError(f"{tf}: {where} has no intrinsics (fl_x or camera_angle_x); add them")
    for k in ("w", "h"):
        if get(k) is not None:
            _number(get(k), tf, where, k, positive=True)
    for k in DISTORTION_KEYS:
        if k in fr and _number(fr[k], tf, where, k) != 0:
            raise DistillError(f"{tf}: {where} distortion {k}={fr[k]} is not supported; undistort the images first")
    for k in ("depth_file_path", EXACT_DEPTH_KEY, "mask_path"):
        if k in fr and not isinstance(fr[k], str):
            raise DistillError(f"{tf}: {where} {k} must be a path string, got {fr[k]!r}")
    return where


def read_transforms(path, max_frames: int | None = None) -> tuple[Path, dict, list[dict], list[str]]:
    """The transforms.json at `path` (the file, or a folder holding one) validated whole before anything it names
    is read: (the file, its document, its first `max_frames` frames, each frame's name for messages). Every error
    names the frame and the key (types, shapes, finiteness, intrinsics); distortion other than zero is refused."""
    p = Path(path)
    tf = p / "transforms.json" if p.is_dir() else p
    if not tf.exists():
        raise DistillError(f"{path}: no transforms.json found; pass a dataset folder written by "
                           "`distill render-dataset` or a nerfstudio/Blender dataset")
    regular_file(tf, "transforms.json")
    try:
        doc = json.loads(tf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DistillError(f"{tf}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise DistillError(f"{tf}: is a JSON {type(doc).__name__}, not an object with 'frames'")
    frames = doc.get("frames") or []
    if not isinstance(frames, list) or not frames:
        raise DistillError(f"{tf}: lists no frames ('frames' must be a non-empty list)")
    for k in DISTORTION_KEYS:
        if k in doc and _number(doc[k], tf, "the file's", k) != 0:
            raise DistillError(f"{tf}: distortion {k}={doc[k]} is not supported; undistort the images first")
    frames = frames[:max_frames] if max_frames else frames
    return tf, doc, frames, [_check_frame(fr, i, doc, tf) for i, fr in enumerate(frames)]


def load_dataset(path, background=(1.0, 1.0, 1.0), max_frames: int | None = None,
                 allow_outside: bool = False) -> Dataset:
    """Read a folder (or file) with a nerfstudio or Blender-synthetic `transforms.json` into OpenCV cameras.

    RGBA images are composited on `background`. Depth (the exact .npy of EXACT_DEPTH_KEY, else
    `depth_file_path` with the file's depth_unit_scale_factor: see _read_depth) and masks (`mask_path`) are read
    when listed. Distortion coefficients other than zero are refused. The whole file is validated before any image
    is read (each error names the frame and the key); files it names must lie inside the dataset's folder unless
    `allow_outside`.
    """
    tf, doc, frames, where = read_transforms(path, max_frames)
    root = tf.parent
    depth_keys = [EXACT_DEPTH_KEY if EXACT_DEPTH_KEY in fr else "depth_file_path" for fr in frames]
    paths = [(_resolve(_inside(root, fr["file_path"], tf, w, "file_path", allow_outside)),
              *(_inside(root, fr[k], tf, w, k, allow_outside) if k in fr else None
                for k in (dk, "mask_path"))) for fr, w, dk in zip(frames, where, depth_keys)]
    depth_scale = doc.get("depth_unit_scale_factor")
    if depth_scale is not None:
        _number(depth_scale, tf, "the file's", "depth_unit_scale_factor", positive=True)
    images, Ks, c2ws, depths, masks, names = [], [], [], [], [], []
    for fr, w_, dk, (ip, dp, mp) in zip(frames, where, depth_keys, paths):
        img = as_float(open_image(ip, "image listed in transforms.json"), background)
        h, w = img.shape[:2]
        get = lambda k, d=None: fr.get(k, doc.get(k, d))  # noqa: E731 - per-frame value overrides the global one
        if get("fl_x") is not None:
            fx = float(get("fl_x")); fy = float(get("fl_y", fx))
            cx = float(get("cx", w / 2)) - 0.5; cy = float(get("cy", h / 2)) - 0.5
        else:
            fx = fy = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
            cx, cy = w / 2 - 0.5, h / 2 - 0.5
        Ks.append([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        c2w = torch.tensor(fr["transform_matrix"], dtype=torch.float64)
        if c2w.shape == (3, 4):
            c2w = torch.cat([c2w, torch.tensor([[0.0, 0, 0, 1]], dtype=torch.float64)])
        c2ws.append(c2w @ GL_FROM_CV.double())
        images.append(torch.from_numpy(img))
        names.append(ip.name)
        if dp is not None:
            depths.append(_read_depth(dp, (h, w), tf, w_, dk, depth_scale))
        if mp is not None:
            m = open_image(mp, "mask listed in transforms.json")
            m = torch.from_numpy(as_float(m)[..., 0] > 0.5)
            if tuple(m.shape) != (h, w):
                raise DistillError(f"{tf}: {w_} mask_path {mp.name} is {m.shape[1]}x{m.shape[0]}, the image "
                                   f"{w}x{h}; give one mask per image of its size")
            masks.append(m)
    sizes = {tuple(im.shape) for im in images}
    if len(sizes) > 1:
        raise DistillError(f"{tf}: images have different sizes {sorted(sizes)}; resize them to one size")
    c2w = torch.stack(c2ws)
    U, _, Vh = torch.linalg.svd(c2w[:, :3, :3])  # re-orthonormalise rotations stored at float precision
    R = U @ Vh
    err = (R - c2w[:, :3, :3]).abs().amax().item()
    if err > 1e-3:
        raise DistillError(f"{tf}: transform_matrix rotations are not orthonormal (error {err:.2e}); "
                           "remove scale from the camera matrices")
    t = c2w[:, :3, 3:]
    cam_from_world = torch.cat([R.transpose(1, 2), -R.transpose(1, 2) @ t], dim=2).float()
    h, w = images[0].shape[:2]
    cams = Camera(torch.tensor(Ks, dtype=torch.float32), cam_from_world, w, h)
    return Dataset(torch.stack(images), cams,
                   torch.stack(depths) if len(depths) == len(images) else None,
                   torch.stack(masks) if len(masks) == len(images) else None, names, root)
