"""pyrender's side of `distill bench render`, run as a script by an interpreter that has pyrender (numpy and
pyrender only: no project import). argv[1]: an .npz with the mesh, texture, cameras and timing settings;
prints {"s": median seconds per call of N cameras (rgb + depth, unlit, mesh resident)} as the last line."""
import json
import statistics
import sys
import time

import numpy as np
import pyrender
import trimesh
from PIL import Image


def main(path: str) -> None:
    d = np.load(path)
    size, repeats, budget = int(d["size"]), int(d["repeats"]), float(d["budget"])
    tex = (np.clip(d["texture"], 0, 1) * 255 + 0.5).astype(np.uint8)
    uv = d["uv"].copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # glTF v down -> trimesh / pyrender v up
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    tm = trimesh.Trimesh(d["vertices"], d["faces"], visual=visual, process=False)
    scene = pyrender.Scene(bg_color=(0, 0, 0, 0), ambient_light=(1.0, 1.0, 1.0))
    scene.add(pyrender.Mesh.from_trimesh(tm))
    K, E = d["K"], d["cam_from_world"]
    poses = []
    for i in range(len(K)):
        world_from_cam = np.eye(4)
        world_from_cam[:3, :3] = E[i, :, :3].T
        world_from_cam[:3, 3] = -E[i, :, :3].T @ E[i, :, 3]
        poses.append(world_from_cam @ np.diag([1.0, -1.0, -1.0, 1.0]))  # OpenCV -> OpenGL camera axes
    cam = pyrender.IntrinsicsCamera(K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2], znear=0.5, zfar=10.0)
    node = scene.add(cam, pose=poses[0])
    r = pyrender.OffscreenRenderer(size, size)

    def call():
        for p in poses:
            scene.set_pose(node, p)
            r.render(scene, flags=pyrender.RenderFlags.FLAT)

    call()
    ts = []
    while len(ts) < repeats and sum(ts) < budget:
        t0 = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t0)
    r.delete()
    print(json.dumps({"s": statistics.median(ts)}))


if __name__ == "__main__":
    main(sys.argv[1])
