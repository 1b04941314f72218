"""Peak memory of decoding and preprocessing one photo (distill reconstruct's path) at several sizes.

Example:
  distill bench images                       # 1, 12 and 48 megapixel JPEGs
  distill bench images --megapixels 1 12 48 --format png
Each size runs in a fresh process: the peak resident memory it adds over the imports (Linux VmHWM, reset
after the imports) while
`read_frames` decodes the file and `model.preprocess_images` resizes it for VGGT (crop mode, 518 wide).
The photos are seeded noise on a gradient, 4:3, written to a temporary folder first.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = """
import json, sys, time
from pathlib import Path
import torch
from model import preprocess_images
from distill.pipeline import read_frames
torch.set_num_threads(1)
def kb(key):
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(key + ":"))
open("/proc/self/clear_refs", "w").write("5")  # the peak (VmHWM) starts again from the current size
base = kb("VmRSS")
t = time.perf_counter()
frames, _ = read_frames(Path(sys.argv[1]), 1)
out = preprocess_images(frames)
seconds = time.perf_counter() - t
print(json.dumps({"extra_mb": (kb("VmHWM") - base) / 1024, "seconds": seconds, "shape": list(out.shape)}))
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--megapixels", type=float, nargs="+", default=[1, 12, 48], help="photo sizes (4:3)")
    p.add_argument("--format", choices=("jpg", "png"), default="jpg")
    p.add_argument("--seed", type=int, default=0)


def _photo(path: Path, megapixels: float, seed: int) -> tuple[int, int]:
    from PIL import Image

    w = int(round((megapixels * 1e6 * 4 / 3) ** 0.5))
    h = int(round(w * 3 / 4))
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0, 200, w, dtype=np.float32)[None, :, None]
    img = (ramp + rng.integers(0, 56, (h, w, 3), dtype=np.uint8)).astype(np.uint8)
    Image.fromarray(img).save(path, quality=90) if path.suffix == ".jpg" else Image.fromarray(img).save(path)
    return w, h


def run(args: argparse.Namespace) -> int:
    from ..errors import DistillError

    if any(m <= 0 for m in args.megapixels):
        raise DistillError(f"--megapixels: {args.megapixels}; pass positive sizes, e.g. 1 12 48")
    rows = []
    with tempfile.TemporaryDirectory(prefix="distill-bench-images-") as d:
        for mp in args.megapixels:
            path = Path(d) / f"photo_{mp:g}mp.{args.format}"
            w, h = _photo(path, mp, args.seed)
            res = subprocess.run([sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True,
                                 cwd=Path.cwd())
            if res.returncode != 0:
                line = (res.stderr.strip().splitlines() or ["killed"])[-1]
                rows.append((f"{w}x{h}", w * h / 1e6, path.stat().st_size / 1e6, None, None, line))
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append((f"{w}x{h}", w * h / 1e6, path.stat().st_size / 1e6, r["extra_mb"], r["seconds"],
                         "x".join(map(str, r["shape"]))))
            path.unlink()
    print(f"| photo ({args.format}) | MP | file MB | peak extra memory MB | seconds | output |")
    print("|---|---|---|---|---|---|")
    for size, mp, mb, extra, sec, shape in rows:
        print(f"| {size} | {mp:.1f} | {mb:.1f} | {'-' if extra is None else f'{extra:.0f}'} | "
              f"{'-' if sec is None else f'{sec:.2f}'} | {shape} |")
    return 0
