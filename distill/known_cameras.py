"""Known cameras for the source views: read from a nerfstudio transforms.json or a COLMAP model (text or binary),
matched to the input frames by file name, and carried through VGGT's preprocessing.

Users often have cameras from COLMAP or a capture rig. `read_known_cameras` reads them (OpenCV convention, pixel
centres at integers, intrinsics of each image at the size the model was made for); `for_frames` picks the
entries of the given frames in their order and maps each K through the resize / crop / pad that
`model.preprocess_images` applied (`model.preprocess_intrinsics`); `GeometrySource.with_cameras` then puts the
predicted depth into the given cameras' frame.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .errors import DistillError

# COLMAP camera model ids -> (name, number of parameters); see COLMAP's documentation of cameras.bin
_COLMAP_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                  4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                  8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class CamerasError(DistillError):
    """A camera file that cannot be read or does not fit the input frames."""


@dataclass(frozen=True)
class KnownCameras:
    """N cameras as read: K [N, 3, 3] in pixels of each image at `sizes[i]` = (height, width), cam_from_world
    [N, 3, 4] (OpenCV), the image names as the file lists them, and what was read (`source`)."""

    K: torch.Tensor
    cam_from_world: torch.Tensor
    sizes: list[tuple[int, int]]
    names: list[str]
    source: str
    camera_ids: tuple[int, ...] = ()  # COLMAP's camera id of each image (empty for transforms.json)

    def __len__(self) -> int:
        return len(self.names)

    def for_frames(self, names: Sequence[str], frame_sizes: Sequence[tuple[int, int]], mode: str = "crop",
                   padded: tuple[int, int] | None = None, final: tuple[int, int] | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """(K [S, 3, 3], cam_from_world [S, 3, 4]) of the frames `names` (matched by file name without folder,
        then without extension) whose decoded sizes are `frame_sizes` (height, width), through VGGT's
        preprocessing (`mode`, the padding of mixed sizes to `padded`, then a resize to `final`, both (H, W))."""
        from model.images import preprocess_intrinsics, scale_intrinsics

        index = {}
        for i, n in enumerate(self.names):
            index.setdefault(Path(n).name, i)
            index.setdefault(Path(n).stem, i)
        Ks, Es = [], []
        for name, (h, w) in zip(names, frame_sizes):
            i = index.get(Path(name).name, index.get(Path(name).stem))
            if i is None:
                raise CamerasError(f"--cameras {self.source}: no camera for frame {name!r}; the file lists "
                                   f"{len(self.names)} images (e.g. {self.names[0]!r}); name the frames as the "
                                   "camera file does")
            K = self.K[i].double()
            kh, kw = self.sizes[i]
            if (kh, kw) != (h, w):  # cameras calibrated at another resolution of the same image
                if abs(kh / h - kw / w) > 0.02 * kw / w:
                    raise CamerasError(f"--cameras {self.source}: image {name!r} is {w}x{h} px but its camera is "
                                       f"for {kw}x{kh} px, another aspect ratio; pass the cameras of these images")
                K = scale_intrinsics(K, w / kw, h / kh)
            K, _ = preprocess_intrinsics(K, h, w, mode, padded)
            if final is not None and padded is not None and tuple(final) != tuple(padded):
                K = scale_intrinsics(K, final[1] / padded[1], final[0] / padded[0])
            Ks.append(K.float())
            Es.append(self.cam_from_world[i].float())
        return torch.stack(Ks), torch.stack(Es)


def _intrinsics(model: str, params: Sequence[float], where: str) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in COLMAP's pixel-corner convention; distortion other than zero is refused."""
    p = list(params)
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") and all(abs(k) == 0 for k in p[3:]):
        return p[0], p[0], p[1], p[2]
    if model in ("OPENCV", "FULL_OPENCV") and all(abs(k) == 0 for k in p[4:]):
        return p[0], p[1], p[2], p[3]
    raise CamerasError(f"{where}: camera model {model} with parameters {p} is not supported (distortion or a "
                       "fisheye); undistort the model first (colmap image_undistorter)")


def _quat_wxyz(q: Sequence[float]) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _finish(intr: dict, images: list, source: str) -> KnownCameras:
    """intr: id -> (width, height, fx, fy, cx, cy) pixel-corner; images: (name, qwxyz, t, camera id)."""
    if not images:
        raise CamerasError(f"{source}: lists no images")
    Ks, Es, sizes, names, cids = [], [], [], [], []
    for name, q, t, cid in images:
        if cid not in intr:
            raise CamerasError(f"{source}: image {name!r} refers to camera {cid}, which is not defined")
        w, h, fx, fy, cx, cy = intr[cid]
        Ks.append([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        Es.append(np.concatenate([_quat_wxyz(q), np.asarray(t, dtype=np.float64)[:, None]], 1))
        sizes.append((int(h), int(w)))
        names.append(name)
        cids.append(int(cid))
    return KnownCameras(torch.tensor(Ks, dtype=torch.float64), torch.tensor(np.stack(Es), dtype=torch.float64),
                        sizes, names, source, tuple(cids))


def _read_colmap_text(d: Path) -> KnownCameras:
    def lines(p: Path) -> list[str]:
        return [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]

    intr = {}
    for ln in lines(d / "cameras.txt"):
        tok = ln.split()
        cid, model, w, h = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
        intr[cid] = (w, h, *_intrinsics(model, [float(x) for x in tok[4:]], str(d / "cameras.txt")))
    images = []
    raw = [ln.rstrip("\n") for ln in (d / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    i = 0
    while i < len(raw):
        tok = raw[i].split()
        if len(tok) < 10:
            i += 1
            continue
        images.append((" ".join(tok[9:]), [float(x) for x in tok[1:5]], [float(x) for x in tok[5:8]], int(tok[8])))
        i += 2  # the line of 2D points follows (possibly empty)
    return _finish(intr, images, str(d))


def _read_colmap_binary(d: Path) -> KnownCameras:
    def unpack(f, fmt: str):
        size = struct.calcsize(fmt)
        data = f.read(size)
        if len(data) != size:
            raise CamerasError(f"{d}: truncated COLMAP binary model")
        return struct.unpack(fmt, data)

    intr = {}
    with open(d / "cameras.bin", "rb") as f:
        for _ in range(unpack(f, "<Q")[0]):
            cid, model_id, w, h = unpack(f, "<iiQQ")
            if model_id not in _COLMAP_MODELS:
                raise CamerasError(f"{d / 'cameras.bin'}: unknown camera model id {model_id}")
            name, n = _COLMAP_MODELS[model_id]
            intr[cid] = (w, h, *_intrinsics(name, unpack(f, f"<{n}d"), str(d / "cameras.bin")))
    images = []
    with open(d / "images.bin", "rb") as f:
        for _ in range(unpack(f, "<Q")[0]):
            _, qw, qx, qy, qz, tx, ty, tz, cid = unpack(f, "<idddddddi")
            name = b""
            while (c := f.read(1)) not in (b"\x00", b""):
                name += c
            n2d = unpack(f, "<Q")[0]
            f.seek(n2d * struct.calcsize("<ddq"), 1)
            images.append((name.decode("utf-8"), [qw, qx, qy, qz], [tx, ty, tz], cid))
    return _finish(intr, images, str(d))


def _read_transforms(p: Path) -> KnownCameras:
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise CamerasError(f"{p}: not valid JSON ({exc})") from None
    frames = doc.get("frames") or []
    if not frames:
        raise CamerasError(f"{p}: lists no frames")
    Ks, Es, sizes, names = [], [], [], []
    for fr in frames:
        def get(k, fr=fr):  # a per-frame value overrides the file's
            v = fr.get(k, doc.get(k))
            if v is None:
                raise CamerasError(f"{p}: frame {fr.get('file_path')!r} has no {k!r}")
            return v
        for k in ("k1", "k2", "k3", "k4", "p1", "p2"):
            if abs(float(fr.get(k, doc.get(k, 0.0)))) > 0:
                raise CamerasError(f"{p}: distortion {k} is not supported; undistort the images first")
        if "fl_x" not in fr and "fl_x" not in doc and "camera_angle_x" in doc:  # Blender synthetic
            w = float(get("w"))
            fx = fy = 0.5 * w / np.tan(0.5 * float(doc["camera_angle_x"]))
            cx, cy = w / 2, float(get("h")) / 2
        else:
            fx, fy = float(get("fl_x")), float(fr.get("fl_y", doc.get("fl_y", get("fl_x"))))
            cx, cy = float(get("cx")), float(get("cy"))
        c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.concatenate([c2w, [[0, 0, 0, 1]]])
        w2c = np.linalg.inv(c2w @ _GL_FROM_CV)
        Ks.append([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        Es.append(w2c[:3])
        sizes.append((int(get("h")), int(get("w"))))
        names.append(str(fr["file_path"]))
    return KnownCameras(torch.tensor(Ks, dtype=torch.float64), torch.tensor(np.stack(Es), dtype=torch.float64),
                        sizes, names, str(p))


def read_known_cameras(path) -> KnownCameras:
    """Cameras from a transforms.json (file, or a folder holding one), or a COLMAP model folder (cameras.txt +
    images.txt, or cameras.bin + images.bin; also found under sparse/0/ or sparse/)."""
    p = Path(path)
    if p.is_file() and p.suffix == ".json":
        return _read_transforms(p)
    if not p.is_dir():
        raise CamerasError(f"--cameras {p}: no such file or folder; pass a transforms.json or a COLMAP model folder")
    for d in (p, p / "sparse" / "0", p / "sparse"):
        if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
            return _read_colmap_text(d)
        if (d / "cameras.bin").is_file() and (d / "images.bin").is_file():
            return _read_colmap_binary(d)
    if (p / "transforms.json").is_file():
        return _read_transforms(p / "transforms.json")
    raise CamerasError(f"--cameras {p}: holds neither transforms.json nor a COLMAP model (cameras.txt + images.txt "
                       "or cameras.bin + images.bin)")


__all__ = ["KnownCameras", "CamerasError", "read_known_cameras"]
