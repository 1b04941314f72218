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
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from renderers import Camera

from ..errors import DistillError

GL_FROM_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
DEPTH_PNG_SCALE = 1e-3                        # metres per unit of a 16-bit depth PNG (millimetres), as nerfstudio
EXACT_DEPTH_KEY = "vggt_distill_depth_path"   # a frame's float32 .npy depth in scene units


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


def _atomic_dir(final: Path):
    final.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))


def write_scene_dataset(out_dir, images: torch.Tensor, cameras: Camera, depths: torch.Tensor | None = None,
                        masks: torch.Tensor | None = None, meta: dict | None = None,
                        overwrite: bool = False) -> Path:
    """Write one scene: images [N, H, W, 3], depths [N, H, W], masks [N, H, W] bool. Atomic: the folder
    appears complete or not at all."""
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass overwrite=True (--overwrite) to replace it")
    n = images.shape[0]
    if len(cameras) != n:
        raise DistillError(f"cameras: {len(cameras)} cameras for {n} images")
    tmp = _atomic_dir(out)
    try:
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
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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


def _read_depth(root: Path, frame: dict, doc: dict) -> torch.Tensor:
    """[H, W] float32 depth of a frame: EXACT_DEPTH_KEY's .npy as stored; else depth_file_path times the file's
    depth_unit_scale_factor, which defaults to 1e-3 for an image (nerfstudio's millimetres) and to 1 for a .npy
    (the scene units earlier datasets hold; nerfstudio would assume millimetres there too)."""
    if EXACT_DEPTH_KEY in frame:
        return torch.from_numpy(np.load(root / frame[EXACT_DEPTH_KEY]).astype(np.float32))
    p = root / frame["depth_file_path"]
    scale = doc.get("depth_unit_scale_factor")
    if p.suffix.lower() == ".npy":
        d = np.load(p).astype(np.float32)
        return torch.from_numpy(d if scale is None else (d * np.float64(scale)).astype(np.float32))
    with Image.open(p) as im:
        raw = np.asarray(im).astype(np.float64)
    return torch.from_numpy((raw * (DEPTH_PNG_SCALE if scale is None else float(scale))).astype(np.float32))


def _read_image(path: Path, background) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("RGBA", "LA", "P"):
                im = im.convert("RGBA")
                a = np.asarray(im, dtype=np.float32)[..., 3:] / 255.0
                rgb = np.asarray(im, dtype=np.float32)[..., :3] / 255.0
                return rgb * a + np.asarray(background, dtype=np.float32) * (1 - a)
            return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except FileNotFoundError:
        raise DistillError(f"{path}: image listed in transforms.json does not exist") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise DistillError(f"{path}: unreadable or corrupt image ({exc}); replace or remove it") from None


def _resolve(root: Path, rel: str) -> Path:
    p = root / rel
    if p.suffix == "" and not p.exists():
        for ext in (".png", ".jpg", ".jpeg"):
            if p.with_suffix(ext).exists():
                return p.with_suffix(ext)
    return p


def load_dataset(path, background=(1.0, 1.0, 1.0), max_frames: int | None = None) -> Dataset:
    """Read a folder (or file) with a nerfstudio or Blender-synthetic `transforms.json` into OpenCV cameras.

    RGBA images are composited on `background`. Depth (_read_depth) and masks
    (`mask_path`) are read when listed. Distortion coefficients other than zero are refused.
    """
    p = Path(path)
    tf = p / "transforms.json" if p.is_dir() else p
    if not tf.exists():
        raise DistillError(f"{path}: no transforms.json found; pass a dataset folder written by "
                           "`distill render-dataset` or a nerfstudio/Blender dataset")
    try:
        doc = json.loads(tf.read_text())
    except json.JSONDecodeError as exc:
        raise DistillError(f"{tf}: not valid JSON ({exc})") from None
    root = tf.parent
    frames = doc.get("frames") or []
    if not frames:
        raise DistillError(f"{tf}: lists no frames")
    for k in ("k1", "k2", "k3", "k4", "p1", "p2"):
        if abs(float(doc.get(k, 0.0))) > 0:
            raise DistillError(f"{tf}: distortion {k}={doc[k]} is not supported; undistort the images first")
    frames = frames[:max_frames] if max_frames else frames
    images, Ks, c2ws, depths, masks, names = [], [], [], [], [], []
    for fr in frames:
        ip = _resolve(root, fr["file_path"])
        img = _read_image(ip, background)
        h, w = img.shape[:2]
        get = lambda k, d=None: fr.get(k, doc.get(k, d))  # noqa: E731 - per-frame value overrides the global one
        if get("fl_x") is not None:
            fx = float(get("fl_x")); fy = float(get("fl_y", fx))
            cx = float(get("cx", w / 2)) - 0.5; cy = float(get("cy", h / 2)) - 0.5
        elif get("camera_angle_x") is not None:
            fx = fy = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
            cx, cy = w / 2 - 0.5, h / 2 - 0.5
        else:
            raise DistillError(f"{tf}: no intrinsics (fl_x or camera_angle_x) for {fr['file_path']}")
        Ks.append([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        c2w = torch.tensor(fr["transform_matrix"], dtype=torch.float64)
        if c2w.shape == (3, 4):
            c2w = torch.cat([c2w, torch.tensor([[0.0, 0, 0, 1]], dtype=torch.float64)])
        c2ws.append(c2w @ GL_FROM_CV.double())
        images.append(torch.from_numpy(img))
        names.append(ip.name)
        if "depth_file_path" in fr or EXACT_DEPTH_KEY in fr:
            depths.append(_read_depth(root, fr, doc))
        if "mask_path" in fr:
            with Image.open(root / fr["mask_path"]) as m:
                masks.append(torch.from_numpy(np.asarray(m.convert("L")) > 127))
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
