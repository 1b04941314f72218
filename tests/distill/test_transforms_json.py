"""distill.data.transforms_json, the one transforms.json reader and writer: a round trip, Blender's camera_angle_x
against a known focal length, what `distill export` writes read back identically by distill.data and the known
cameras, distortion and non-rotations refused with the file, the frame and the fix named."""
import json
import math
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from distill.data import load_dataset, read_transforms, transforms_document
from distill.data.transforms_json import camera_angle_to_focal, dumps, focal_to_camera_angle
from distill.errors import DistillError
from distill.export import write_transforms_json
from distill.known_cameras import read_known_cameras
from renderers import Camera


def _cams(n=4, w=40, h=30):
    cams = Camera.orbit(n, 3.0, elevation_deg=25, width=w, height=h, fov_x_deg=55)
    K = cams.K.clone()
    K[:, 1, 1] *= 1.1                            # non-square pixels
    K[:, 0, 2] += torch.arange(n) * 0.75 - 1.0   # principal points off centre, each its own
    K[:, 1, 2] -= 0.25
    return Camera(K, cams.cam_from_world, w, h)


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def test_round_trip_gives_the_same_cameras(tmp_path):
    cams = _cams()
    doc = transforms_document(cams, [f"images/{i}.png" for i in range(len(cams))])
    t = read_transforms(_write(tmp_path / "transforms.json", doc))
    K, sizes = t.intrinsics()
    assert sizes == [(30, 40)] * 4 and K.dtype == torch.float64
    torch.testing.assert_close(K, cams.K.double(), atol=1e-6, rtol=0)
    torch.testing.assert_close(t.cam_from_world, cams.cam_from_world.double(), atol=1e-6, rtol=0)
    # on disk: OpenGL axes (the camera looks along -z of transform_matrix) and pixel-corner principal points
    c2w = np.asarray(doc["frames"][0]["transform_matrix"])
    centre = cams.world_from_cam[0, :3, 3].double().numpy()
    assert np.allclose(c2w[:3, 3], centre) and np.dot(-c2w[:3, 2], -centre / np.linalg.norm(centre)) > 0.999
    assert doc["frames"][1]["cx"] == pytest.approx(float(cams.K[1, 0, 2]) + 0.5)


def test_camera_angle_x_against_a_known_focal_length(tmp_path):
    """Blender's lego scene: camera_angle_x 0.6911112070083618 over 800 px is a focal length of 1111.111 px."""
    angle = 0.6911112070083618
    assert camera_angle_to_focal(angle, 800) == pytest.approx(1111.1110311937682, abs=1e-9)
    assert focal_to_camera_angle(1111.1110311937682, 800) == pytest.approx(angle, abs=1e-12)
    assert camera_angle_to_focal(math.pi / 2, 64) == pytest.approx(32.0)  # 90 degrees: half the width
    doc = {"camera_angle_x": angle, "w": 800, "h": 800,
           "frames": [{"file_path": "r_0", "transform_matrix": np.eye(4).tolist()}]}
    K, sizes = read_transforms(_write(tmp_path / "transforms.json", doc)).intrinsics()
    assert K[0, 0, 0] == pytest.approx(1111.1110311937682) and K[0, 1, 1] == K[0, 0, 0]
    assert (K[0, 0, 2], K[0, 1, 2]) == (399.5, 399.5)  # the image centre, in pixel-centre coordinates
    K2, _ = read_transforms(tmp_path / "transforms.json").intrinsics([(400, 400)])  # the images' own size
    assert K2[0, 0, 0] == pytest.approx(1111.1110311937682 / 2)
    # a file with fl_x only (no fl_y): the same focal length both ways
    doc = {"fl_x": 50.0, "w": 64, "h": 48, "frames": [{"file_path": "a", "transform_matrix": np.eye(4).tolist()}]}
    K, _ = read_transforms(_write(tmp_path / "transforms.json", doc)).intrinsics()
    assert K[0, 1, 1] == 50.0 and (K[0, 0, 2], K[0, 1, 2]) == (31.5, 23.5)


def test_exported_file_is_read_back_by_the_loader_identically(tmp_path):
    cams = _cams()
    names = [f"{i:04d}.png" for i in range(len(cams))]
    (tmp_path / "ds" / "images").mkdir(parents=True)
    for n in names:
        Image.new("RGB", (cams.width, cams.height), (90, 120, 150)).save(tmp_path / "ds" / "images" / n)
    tf = write_transforms_json(tmp_path / "ds" / "transforms.json", cams, names,
                               image_dir=(tmp_path / "ds" / "images").resolve())  # absolute: written relative
    assert json.loads(tf.read_text())["frames"][0]["file_path"] == "images/0000.png"
    shutil.move(tmp_path / "ds", tmp_path / "moved")  # relative to the file: the folder moves as a whole
    ds = load_dataset(tmp_path / "moved")
    known = read_known_cameras(tmp_path / "moved" / "transforms.json")
    assert torch.equal(ds.cameras.K, known.K.float()) and torch.equal(ds.cameras.cam_from_world,
                                                                      known.cam_from_world.float())
    torch.testing.assert_close(ds.cameras.K, cams.K, atol=1e-6, rtol=0)
    torch.testing.assert_close(ds.cameras.cam_from_world, cams.cam_from_world, atol=1e-6, rtol=0)


def test_distortion_is_refused_naming_the_file_and_the_fix(tmp_path):
    doc = transforms_document(_cams(2), ["a.png", "b.png"])
    doc["frames"][1]["k1"] = -0.05
    tf = _write(tmp_path / "transforms.json", doc)
    for read in (read_transforms, load_dataset, read_known_cameras):
        with pytest.raises(DistillError, match=r"transforms.json: frame 1 \(b.png\) distortion k1=-0.05.*undistort"):
            read(tf)
    carried = read_transforms(tf, pinhole=False)  # for a caller that undistorts: read and carried
    assert carried.distortion.tolist() == [[0.0] * 6, [-0.05, 0, 0, 0, 0, 0]]
    doc["frames"][1]["k1"] = 0.0
    doc["p2"] = 1e-3                              # the file's coefficient applies to every frame
    with pytest.raises(DistillError, match=r"frame 0 \(a.png\) distortion p2=0.001"):
        read_transforms(_write(tf, doc))
    doc["p2"] = 0.0
    doc["camera_model"] = "OPENCV_FISHEYE"        # zero coefficients, but not a pinhole camera
    with pytest.raises(DistillError, match="OPENCV_FISHEYE.*not a pinhole camera.*undistort"):
        read_transforms(_write(tf, doc))


def test_rotations_are_orthonormalised_and_non_rotations_refused(tmp_path):
    cams = _cams(3)
    doc = transforms_document(cams, ["a.png", "b.png", "c.png"])
    g = np.random.default_rng(0)
    for fr in doc["frames"]:  # a file's float precision, and a little more
        fr["transform_matrix"] = (np.asarray(fr["transform_matrix"]) + np.pad(
            g.normal(0, 1e-5, (3, 3)), ((0, 1), (0, 1)))).tolist()
    E = read_transforms(_write(tmp_path / "transforms.json", doc)).cam_from_world
    R = E[:, :, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3),
                               atol=1e-12, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(E, cams.cam_from_world.double(), atol=1e-4, rtol=0)
    scaled = json.loads(dumps(doc))
    scaled["frames"][2]["transform_matrix"] = (np.diag([1.1, 1.1, 1.1, 1.0]) @ np.asarray(
        scaled["frames"][2]["transform_matrix"])).tolist()
    with pytest.raises(DistillError, match=r"frame 2 \(c.png\) transform_matrix rotation is not orthonormal"):
        read_transforms(_write(tmp_path / "transforms.json", scaled))
    mirrored = json.loads(dumps(doc))
    mirrored["frames"][1]["transform_matrix"] = (np.diag([-1.0, 1, 1, 1]) @ np.asarray(
        mirrored["frames"][1]["transform_matrix"])).tolist()
    with pytest.raises(DistillError, match=r"frame 1 \(b.png\) transform_matrix rotation is a reflection"):
        read_transforms(_write(tmp_path / "transforms.json", mirrored))


def test_images_at_another_size_than_w_h_get_their_intrinsics_scaled(tmp_path):
    """nerfstudio's images_2/: fl_x, fl_y, cx, cy are in pixels of the file's w x h; an image at half that
    size has half of each (in pixel-edge units, then the -0.5 of pixel centres), an image of another aspect
    ratio is refused naming the frame."""
    doc = {"fl_x": 100.0, "fl_y": 110.0, "cx": 64.0, "cy": 40.0, "w": 128, "h": 81,
           "frames": [{"file_path": "a", "transform_matrix": np.eye(4).tolist()}]}
    t = read_transforms(_write(tmp_path / "transforms.json", doc))
    K_file, _ = t.intrinsics()
    K_half, _ = t.intrinsics([(41, 64)])  # 81 / 2 rounded up
    assert (K_file[0, 0, 0], K_file[0, 0, 2]) == (100.0, 63.5)
    assert K_half[0, 0, 0] == pytest.approx(50.0) and K_half[0, 1, 1] == pytest.approx(110.0 * 41 / 81)
    assert K_half[0, 0, 2] == pytest.approx(32.0 - 0.5) and K_half[0, 1, 2] == pytest.approx(40.0 * 41 / 81 - 0.5)
    torch.testing.assert_close(t.intrinsics([(81, 128)])[0], K_file)  # the file's size: as is
    with pytest.raises(DistillError, match=r"frame 0.*128x81.*64x64.*aspect ratio"):
        t.intrinsics([(64, 64)])
    # the loader reads the image's size: a half-size PNG gets the half-size K
    Image.fromarray(np.zeros((41, 64, 3), np.uint8)).save(tmp_path / "a.png")
    doc["frames"][0]["file_path"] = "a.png"
    _write(tmp_path / "transforms.json", doc)
    torch.testing.assert_close(load_dataset(tmp_path).cameras.K[0].double(), K_half[0], atol=1e-5, rtol=0)
