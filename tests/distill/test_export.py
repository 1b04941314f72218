"""distill.export and `distill export`: files written atomically, read back by trimesh, our COLMAP parser and
distill.data's transforms.json reader with the same counts, cameras and texture."""
import json

import numpy as np
import pytest
import torch

from renderers import Camera, GLRenderer, Material, Mesh

from distill._synthetic import box_over_ground, orbit_cameras
from distill.export import (ExportError, atomic_write, quat_wxyz_to_rotation, read_colmap_text,
                            read_transforms_json, rotation_to_quat_wxyz, write_colmap_text, write_glb, write_obj,
                            write_ply_points, write_transforms_json)


@pytest.fixture(scope="module")
def textured():
    """A box with a distinctive texture: vertical ramp in red, horizontal in green (so a v flip shows)."""
    from renderers import primitives
    v, f, uv = primitives.box()
    h, w = 32, 48
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    tex = torch.stack([yy, xx, torch.full_like(xx, 0.25)], -1)
    return Mesh(v, f, uv=uv, texture=tex, material=Material.unlit(), name="crate")


def _glb_texcoords(path) -> np.ndarray:
    """TEXCOORD_0 of the first primitive, read straight from the GLB's JSON and binary chunks."""
    import struct
    b = path.read_bytes()
    n = struct.unpack("<I", b[12:16])[0]
    doc = json.loads(b[20:20 + n])
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = 20 + n + 8 + view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(b[start:start + 8 * acc["count"]], dtype="<f4").reshape(-1, 2)


def test_glb_round_trip_keeps_counts_uv_and_texture(tmp_path, textured):
    import trimesh
    p = write_glb(tmp_path / "m.glb", textured)
    tm = trimesh.load(p, force="mesh", process=False)
    assert len(tm.vertices) == textured.vertices.shape[0] and len(tm.faces) == textured.num_faces
    np.testing.assert_allclose(tm.vertices, textured.vertices.numpy(), atol=1e-6)
    img = np.asarray(tm.visual.material.baseColorTexture.convert("RGB"))
    assert img.shape == (32, 48, 3)
    np.testing.assert_allclose(img / 255.0, textured.texture.numpy(), atol=1 / 255 + 1e-6)
    # trimesh shows uv v-up: the colour under each vertex's uv is the same texel as in our v-down convention
    uv_ours = np.stack([tm.visual.uv[:, 0], 1 - tm.visual.uv[:, 1]], 1)
    np.testing.assert_allclose(uv_ours, textured.uv.numpy(), atol=1e-6)
    np.testing.assert_allclose(_glb_texcoords(p), textured.uv.numpy(), atol=1e-6)  # glTF stores v down, as we do
    with pytest.raises(ExportError, match="exists; pass overwrite=True"):
        write_glb(p, textured)
    write_glb(p, textured, overwrite=True)


def test_obj_round_trip_flips_v(tmp_path, textured):
    import trimesh
    paths = write_obj(tmp_path / "m.obj", textured)
    assert [q.name for q in paths] == ["m.obj", "m.mtl", "m.png"] and all(q.exists() for q in paths)
    assert "map_Kd m.png" in (tmp_path / "m.mtl").read_text()
    tm = trimesh.load(tmp_path / "m.obj", force="mesh", process=False)
    assert len(tm.faces) == textured.num_faces
    # every face corner keeps its position and its (flipped back) uv
    ours = torch.cat([textured.vertices[textured.faces].reshape(-1, 3), textured.uv[textured.faces].reshape(-1, 2)], 1)
    theirs = np.concatenate([tm.vertices[tm.faces].reshape(-1, 3),
                             np.stack([tm.visual.uv[:, 0], 1 - tm.visual.uv[:, 1]], 1)[tm.faces].reshape(-1, 2)], 1)
    np.testing.assert_allclose(np.sort(theirs, axis=0), np.sort(ours.numpy(), axis=0), atol=1e-5)
    assert "vt 0 0" in (tmp_path / "m.obj").read_text()  # uv (0, 1) (bottom-left texel row) is written v-up = 0
    with pytest.raises(ExportError, match="m.mtl: exists"):
        (tmp_path / "m.obj").unlink()
        write_obj(tmp_path / "m.obj", textured)
    assert not (tmp_path / "m.obj").exists()  # refused before writing anything


def test_ply_points_with_colour_and_confidence(tmp_path):
    import trimesh
    g = torch.Generator().manual_seed(0)
    pts, cols, conf = torch.randn(500, 3, generator=g), torch.rand(500, 3, generator=g), torch.rand(500, generator=g)
    p = write_ply_points(tmp_path / "p.ply", pts, cols, conf)
    pc = trimesh.load(p)
    assert len(pc.vertices) == 500
    np.testing.assert_allclose(pc.vertices, pts.numpy(), atol=1e-6)
    np.testing.assert_array_equal(pc.colors[:, :3], (cols.numpy() * 255 + 0.5).astype(np.uint8))
    raw = pc.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(raw["confidence"], conf.numpy())
    with pytest.raises(ExportError, match="colors"):
        write_ply_points(tmp_path / "q.ply", pts, cols[:3])


def test_quaternion_wxyz_round_trip():
    cams = orbit_cameras(7, size=32, elevation_deg=60)
    for R in cams.cam_from_world[:, :, :3].double().numpy():
        q = rotation_to_quat_wxyz(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_wxyz_to_rotation(q), R, atol=1e-6)
    R = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: trace < 0 branch
    np.testing.assert_allclose(rotation_to_quat_wxyz(R), [0, 1, 0, 0], atol=1e-12)


def test_colmap_text_round_trip(tmp_path):
    cams = orbit_cameras(5, size=64)
    K = cams.K.clone()
    K[:, 0, 2] += 1.3  # an off-centre principal point
    cams = Camera(K, cams.cam_from_world, 64, 48)
    pts = torch.randn(100, 3, generator=torch.Generator().manual_seed(0))
    cols = torch.rand(100, 3, generator=torch.Generator().manual_seed(1))
    names = [f"view_{i}.png" for i in range(5)]
    write_colmap_text(tmp_path / "sparse", cams, names, pts, cols)
    model = read_colmap_text(tmp_path / "sparse")
    assert model.names == names and model.points.shape == (100, 3)
    assert torch.allclose(model.cameras.cam_from_world, cams.cam_from_world, atol=1e-6)
    assert torch.allclose(model.cameras.K, cams.K, atol=1e-5)
    assert (model.cameras.width, model.cameras.height) == (64, 48)
    np.testing.assert_array_equal(model.colors, (cols.numpy() * 255 + 0.5).astype(np.uint8))
    # COLMAP's principal point is in pixel-corner coordinates: ours + 0.5
    first = [ln for ln in (tmp_path / "sparse" / "cameras.txt").read_text().splitlines() if not ln.startswith("#")][0]
    assert first.split()[1] == "PINHOLE" and float(first.split()[6]) == pytest.approx(float(K[0, 0, 2]) + 0.5)
    with pytest.raises(ExportError, match="exists"):
        write_colmap_text(tmp_path / "sparse", cams, names)
    with pytest.raises(ExportError, match="whitespace"):
        write_colmap_text(tmp_path / "other", cams, ["a b"] * 5)


def test_transforms_json_opengl_convention(tmp_path):
    cams = orbit_cameras(4, size=40)
    p = write_transforms_json(tmp_path / "transforms.json", cams)
    doc = json.loads(p.read_text())
    c2w = np.asarray(doc["frames"][0]["transform_matrix"])
    cv = cams.world_from_cam[0].double().numpy()
    np.testing.assert_allclose(c2w[:, 0], cv[:, 0], atol=1e-6)   # x kept
    np.testing.assert_allclose(c2w[:, 1:3], -cv[:, 1:3], atol=1e-6)  # y, z negated
    back, files = read_transforms_json(p)
    assert files[0] == "images/0000.png"
    assert torch.allclose(back.cam_from_world, cams.cam_from_world, atol=1e-5)
    assert torch.allclose(back.K, cams.K, atol=1e-5)


def test_atomic_write_leaves_no_temporary(tmp_path):
    atomic_write(tmp_path / "a.bin", b"123")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.bin"]
    with pytest.raises(ExportError):
        atomic_write(tmp_path / "a.bin", b"4")
    assert (tmp_path / "a.bin").read_bytes() == b"123"


def test_export_command_writes_every_format(tmp_path):
    """`distill export` on a dataset written by distill.data; outputs opened by trimesh and the readers."""
    import trimesh
    from distill.commands import export as cmd
    from distill.data import load_dataset, write_scene_dataset
    import argparse

    scene = box_over_ground(texture_size=64)
    cams = orbit_cameras(4, size=96)
    res = GLRenderer().render(scene, cams)
    write_scene_dataset(tmp_path / "ds", res.rgb, cams, res.depth, res.mask)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    args = parser.parse_args([str(tmp_path / "ds"), "--out", str(tmp_path / "out"), "--faces", "3000",
                              "--texture", "256", "--points", "2000", "--poisson-depth", "7"])
    assert cmd.run(args) == 0
    out = tmp_path / "out"
    glb = trimesh.load(out / "mesh.glb", force="mesh", process=False)
    assert 0 < len(glb.faces) <= 3000 and glb.visual.material.baseColorTexture.size == (256, 256)
    obj = trimesh.load(out / "mesh.obj", force="mesh", process=False)
    assert len(obj.faces) == len(glb.faces)
    assert len(trimesh.load(out / "points.ply").vertices) == 2000
    model = read_colmap_text(out / "colmap")
    assert model.names == ["0000.png", "0001.png", "0002.png", "0003.png"] and len(model.points) == 2000
    assert torch.allclose(model.cameras.cam_from_world, cams.cam_from_world, atol=1e-5)
    ds = load_dataset(out / "transforms.json", allow_outside=True)  # its images are the dataset's: distill.data's reader finds the images through the relative path
    assert len(ds) == 4 and torch.allclose(ds.cameras.K, cams.K, atol=1e-4)
    assert torch.allclose(ds.cameras.cam_from_world, cams.cam_from_world, atol=1e-5)
    with pytest.raises(ExportError, match="exists"):
        cmd.run(args)
    args.formats = "ply,nope"
    with pytest.raises(ValueError, match="--formats"):
        cmd.run(args)
