"""Shared renderer fixtures: a camera with an off-centre principal point, fx != fy and a non-square image."""
import pytest
import torch

from renderers import Camera, Mesh, Scene
from renderers import primitives as P


@pytest.fixture
def odd_camera() -> Camera:
    K = torch.tensor([[66.0, 0.0, 31.3], [0.0, 58.0, 21.6], [0.0, 0.0, 1.0]])  # 72 x 48, cx, cy off-centre
    return Camera.look_at((3.0, 2.0, 1.5), (0.0, 0.0, 0.0), K=K, width=72, height=48)


@pytest.fixture
def textured_sphere() -> Mesh:
    v, f, uv = P.uv_sphere(radius=1.0, rings=24, segments=48)
    g = torch.Generator().manual_seed(0)
    tex = torch.rand(16, 32, 3, generator=g)
    return Mesh(v, f, uv=uv, texture=tex, name="sphere")


@pytest.fixture
def box_and_sphere_scene() -> Scene:
    """A box partly in front of a sphere (occlusion inside the mask) for the camera above."""
    sv, sf, _ = P.uv_sphere(radius=0.8, rings=24, segments=48)
    bv, bf, _ = P.box(size=(0.6, 0.6, 0.6), center=(0.9, 0.6, 0.4))
    return Scene([Mesh(sv, sf, name="sphere"), Mesh(bv, bf, name="box")])
