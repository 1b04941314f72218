"""Procedural scenes and the transforms.json writer/reader."""
import json

import numpy as np
import pytest
import torch
from PIL import Image

from distill.data import load_dataset, make_scene, write_scene_dataset
from distill.errors import DistillError
from renderers import Camera


def test_scene_generator_is_seeded():
    a, b, c = make_scene(3), make_scene(3), make_scene(4)
    assert a.shapes == b.shapes
    for ma, mb in zip(a.scene.meshes, b.scene.meshes):
        assert torch.equal(ma.vertices, mb.vertices) and torch.equal(ma.texture, mb.texture)
    assert [m.vertices.shape for m in a.scene.meshes] != [m.vertices.shape for m in c.scene.meshes] or \
        not torch.equal(a.scene.meshes[0].vertices, c.scene.meshes[0].vertices)


def test_objects_rest_on_ground_and_frame_fits():
    for seed in range(5):
        p = make_scene(seed)
        objs = [m for m in p.scene.meshes if m.name != "ground"]
        zmin = min(float(m.vertices[:, 2].min()) for m in objs)
        assert -1e-5 <= zmin < 0.05
        cams = p.orbit(6, 32, 32)
        for m in objs:  # every object's vertices project inside every orbit view
            uv, z = cams.project(m.vertices)
            assert (z > 0).all()
            assert (uv >= -0.5).all() and (uv[..., 0] <= 31.5).all() and (uv[..., 1] <= 31.5).all()


def test_glossy_and_glass_on_request():
    p = make_scene(1, num_objects=3, glossy=True, glass=True)
    kinds = [m.material.kind for m in p.scene.meshes]
    assert "rough_conductor" in kinds and "rough_dielectric" in kinds


def test_dataset_round_trip(tmp_path):
    cams = Camera.orbit(3, 4.0, width=20, height=12)
    K = cams.K.clone()
    K[:, 0, 2] = 7.25  # principal point off centre: the +0.5 corner convention must round-trip
    cams = Camera(K, cams.cam_from_world, 20, 12)
    g = torch.Generator().manual_seed(0)
    imgs = torch.rand(3, 12, 20, 3, generator=g)
    depth = torch.rand(3, 12, 20, generator=g) * 5
    mask = depth > 1
    write_scene_dataset(tmp_path / "s", imgs, cams, depth, mask)
    with pytest.raises(FileExistsError):
        write_scene_dataset(tmp_path / "s", imgs, cams, depth, mask)
    ds = load_dataset(tmp_path / "s")
    assert torch.allclose(ds.cameras.cam_from_world, cams.cam_from_world, atol=1e-5)
    assert torch.allclose(ds.cameras.K, cams.K, atol=1e-5)
    assert (ds.images - imgs).abs().max() <= 0.5 / 255 + 1e-6
    assert torch.equal(ds.depths, depth) and torch.equal(ds.masks, mask)
    doc = json.loads((tmp_path / "s" / "transforms.json").read_text())
    assert doc["frames"][0]["cx"] == pytest.approx(7.75)  # nerfstudio: pixel-corner coordinates
    # OpenGL convention on disk: the camera looks along -z of its transform_matrix
    c2w = torch.tensor(doc["frames"][0]["transform_matrix"])
    fwd = -c2w[:3, 2]
    to_origin = -c2w[:3, 3] / c2w[:3, 3].norm()
    assert torch.dot(fwd, to_origin) > 0.999


def test_blender_synthetic_reader(tmp_path):
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[2:6, 2:6] = (255, 0, 0, 255)
    (tmp_path / "train").mkdir()
    Image.fromarray(rgba, "RGBA").save(tmp_path / "train" / "r_0.png")
    c2w = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0], [0, 0, 0, 1]]  # Blender camera at z=4 looking down -z
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0", "transform_matrix": c2w}]}))
    ds = load_dataset(tmp_path, background=(1, 1, 1))
    assert ds.images.shape == (1, 8, 8, 3)
    assert torch.allclose(ds.images[0, 0, 0], torch.ones(3)) and torch.allclose(ds.images[0, 3, 3], torch.tensor([1.0, 0, 0]))
    uv, z = ds.cameras.project(torch.tensor([[0.0, 0.0, 0.0]]))  # the origin is straight ahead, at the centre
    assert z.item() == pytest.approx(4.0) and torch.allclose(uv[0, 0], torch.tensor([3.5, 3.5]), atol=1e-4)


def test_reader_errors(tmp_path):
    with pytest.raises(DistillError, match="transforms.json"):
        load_dataset(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": 0.7, "frames": [{"file_path": "missing.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(DistillError, match="does not exist"):
        load_dataset(tmp_path)
    (tmp_path / "bad.png").write_bytes(b"not a png")
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": 0.7, "frames": [{"file_path": "bad.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(DistillError, match="corrupt"):
        load_dataset(tmp_path)
