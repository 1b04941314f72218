"""Free disk space: checked against an estimate of a command's outputs before the compute (as the read-only probe,
distill.fsio.check_writable, is), and a disk that fills during a write reported as one line.

A full disk used to be found only when the last file was written, after the whole run (`demo`: 62 s), or showed
torch's zip-writer error (`RuntimeError: [enforce fail at inline_container.cc:672]`). The estimates are upper
bounds from the sizes involved (a PNG at most its raw RGB, the mesh's faces and texture, the points and their
COLMAP tracks), plus MARGIN: the outputs are written to a temporary folder next to the old one, so both must fit.
"""
from __future__ import annotations

import errno
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import DistillError

MARGIN = 1.1               # the estimate times this, plus SLACK, must be free
SLACK = 1 << 20
_FULL = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(DistillError):
    """Not enough free disk space for an output: the path, what is free, what is needed, what to do."""


def mb(n: float) -> str:
    """Bytes as MB (GB from 10 GB), one decimal."""
    return f"{n / 2**30:.1f} GB" if n >= 10 * 2**30 else f"{n / 2**20:.1f} MB"


def free_bytes(path) -> tuple[int, Path]:
    """(bytes an unprivileged writer may still use, the folder measured) on the file system `path` will be
    written to: that of its nearest existing folder."""
    base = Path(path)
    while not base.is_dir() and base != base.parent:
        base = base.parent
    st = os.statvfs(base)
    return st.f_bavail * st.f_frsize, base


def check_free(out, need: int, what: str, hint: str) -> None:
    """Refuse, before the work, an output `out` whose disk has less free than `need` bytes (times MARGIN, plus
    SLACK); `what` names the outputs, `hint` what to do."""
    free, base = free_bytes(out)
    want = int(need * MARGIN) + SLACK
    if free < want:
        raise DiskFullError(f"{out}: the disk is full: {mb(free)} free in {base}, about {mb(want)} needed for "
                            f"{what}; free space or {hint}")


@contextmanager
def disk_full_as_error(path, what: str, hint: str) -> Iterator[None]:
    """Turn a disk that fills while the block writes `path` (OSError ENOSPC / EDQUOT) into one DiskFullError naming
    `path`, what is free and what to do; `what` says what was not written (and what survives)."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in _FULL:
            raise
        free, _ = free_bytes(path)
        raise DiskFullError(f"{path}: the disk is full ({mb(free)} free): {what}; free space or {hint}") from None


class _Recording:
    """A binary file that keeps the OSError of a failed write: torch.save replaces it with its zip writer's
    RuntimeError, which names neither the file nor the reason."""

    def __init__(self, f) -> None:
        self.f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.f.flush()


def torch_save(obj, path: Path) -> None:
    """torch.save of `obj` to file `path`; a failed write raises its own OSError (ENOSPC: the disk is full), not
    torch's `RuntimeError: [enforce fail at inline_container.cc]`."""
    import torch

    with open(path, "wb") as f:
        rec = _Recording(f)
        try:
            torch.save(obj, rec)
        except RuntimeError:
            if rec.error is not None:
                raise rec.error from None
            raise


def tensor_bytes(obj) -> int:
    """Bytes of the tensors in a nested dict / list / tuple (a checkpoint's state): what torch.save writes, less
    a few KB of structure."""
    import torch

    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v) for v in obj)
    return 0


# ----------------------------------------------------------------------------- estimates of outputs

def points_bytes(points: int, colmap_points: int, views: int) -> int:
    """points.ply (xyz, rgb, confidence) and a COLMAP model of `colmap_points` points each observed by up to
    `views` views: every observation is a 2D point in images.txt / .bin and a track entry in points3D.txt / .bin."""
    return points * 24 + colmap_points * (160 + 80 * views)


def mesh_bytes(faces: int, texture: int) -> int:
    """mesh.glb and mesh.obj (+ MTL) of `faces` faces (about half as many vertices) with a texture of `texture`
    texels a side in each (PNG at most raw RGB)."""
    return faces * 160 + 2 * texture * texture * 3


def report_bytes(views: int, frames: int, height: int, width: int, faces: int, texture: int,
                 truth: int = 0) -> int:
    """What distill.pipeline.reconstruct writes for `views` source views and `frames` novel views of height x width:
    per source view its image, depth and teacher PNG; per novel view its PNG and a GIF frame, the strip of up to
    8 + truth, four PNGs per view with truth; the mesh, points and COLMAP model; report.html (the GLB in base64,
    three.js, plots)."""
    px = height * width
    images = px * 3 * (3 * views + frames + 8 + 5 * truth) + px * frames
    points = min(200_000, views * px)
    mesh = mesh_bytes(faces, texture)
    return images + mesh + points_bytes(points, min(points, 50_000), views) + mesh * 4 // 3 + (2 << 20)


def dataset_bytes(scenes: int, views: int, height: int, width: int) -> int:
    """distill.data.write_scene_dataset's files: per view an RGB PNG, float32 depth (.npy) and a mask PNG."""
    return scenes * views * (height * width * (3 + 4 + 1) + 4096)


__all__ = ["DiskFullError", "check_free", "dataset_bytes", "disk_full_as_error", "free_bytes", "mesh_bytes",
           "points_bytes", "report_bytes", "tensor_bytes", "torch_save"]
