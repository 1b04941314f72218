"""Runs xatlas in a child process (it can segfault or hang on some meshes): `python -m distill._xatlas_worker IN OUT`.

IN (npz): vertices [V, 3] float32, faces [F, 3] uint32, chunk [F] int (each chunk is added as its own mesh),
resolution, padding. OUT (npz): per chunk c, vmapping_c [V_c] (index into the input vertices), faces_c [F_c, 3]
(into this chunk's output vertices), uv_c [V_c, 2] in [0, 1]; plus atlas_count, width, height.
Test hook: DISTILL_XATLAS_FAULT=crash|hang makes the child abort or sleep instead of working.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np


def main(argv: list[str]) -> int:
    src, dst = argv[1], argv[2]
    fault = os.environ.get("DISTILL_XATLAS_FAULT", "")
    if fault == "crash":
        os.abort()
    if fault == "hang":
        time.sleep(3600)
    import xatlas

    data = np.load(src)
    V, F, chunk = data["vertices"].astype(np.float32), data["faces"].astype(np.uint32), data["chunk"]
    resolution, padding = int(data["resolution"]), int(data["padding"])
    n_chunks = int(chunk.max()) + 1 if chunk.size else 0
    used_per_chunk = []

    def build(res: int):
        atlas = xatlas.Atlas()
        used_per_chunk.clear()
        for c in range(n_chunks):
            fc = F[chunk == c]
            used, local = np.unique(fc.reshape(-1), return_inverse=True)
            used_per_chunk.append(used)
            atlas.add_mesh(np.ascontiguousarray(V[used]), np.ascontiguousarray(local.reshape(-1, 3).astype(np.uint32)))
        pack = xatlas.PackOptions()
        pack.padding = padding
        pack.bilinear = True
        pack.resolution = res
        pack.create_image = False
        atlas.generate(chart_options=xatlas.ChartOptions(), pack_options=pack)
        return atlas

    atlas = build(resolution)
    if atlas.atlas_count > 1:  # the charts did not fit one page at that resolution: let xatlas pick the scale
        atlas = build(0)
    out = {"atlas_count": np.int64(atlas.atlas_count), "width": np.int64(atlas.width),
           "height": np.int64(atlas.height), "n_chunks": np.int64(n_chunks)}
    for c in range(n_chunks):
        vmap, idx, uv = atlas[c]
        out[f"vmapping_{c}"] = used_per_chunk[c][vmap].astype(np.int64)
        out[f"faces_{c}"] = idx.astype(np.int64)
        out[f"uv_{c}"] = uv.astype(np.float32)
    tmp = dst + ".tmp.npz"
    np.savez(tmp, **out)
    os.replace(tmp, dst)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
