"""DINOv2 patch embedding: positional-embedding interpolation for sizes other than 518 against a direct
antialiased bicubic computation (PIL-style kernel a=-0.5, support widened when shrinking)."""
import math

import pytest
import torch

from model.dino import DinoBackbone


def cubic(x, a=-0.5):
    x = abs(x)
    if x < 1:
        return ((a + 2) * x - (a + 3)) * x * x + 1
    if x < 2:
        return (((x - 5) * x + 8) * x - 4) * a
    return 0.0


def bicubic_matrix(n_in, n_out):
    """Row i holds the weights of output i over the n_in inputs (float64)."""
    scale = n_in / n_out
    stretch = max(scale, 1.0)
    m = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        centre = (i + 0.5) * scale
        lo = max(int(centre - 2 * stretch + 0.5), 0)
        hi = min(int(centre + 2 * stretch + 0.5), n_in)
        for j in range(lo, hi):
            m[i, j] = cubic((j - centre + 0.5) / stretch)
        m[i] /= m[i].sum()
    return m


@pytest.mark.parametrize("rows,cols", [(16, 16), (11, 16), (25, 37), (37, 20), (40, 45)])
def test_positional_embedding_interpolation(rows, cols):
    torch.manual_seed(0)
    net = DinoBackbone(img_size=518, patch_size=14, dim=6, depth=1, num_heads=2, num_register_tokens=4)
    pos = net.pos_embed.detach().double()
    grid = pos[0, 1:].reshape(37, 37, 6)
    expect = torch.einsum("ri,ijc,qj->rqc", bicubic_matrix(37, rows), grid, bicubic_matrix(37, cols))
    got = net.positional_embedding(rows, cols).detach()
    assert got.shape == (1, 1 + rows * cols, 6)
    assert torch.equal(got[0, 0], net.pos_embed[0, 0].detach())
    assert torch.allclose(got[0, 1:].double(), expect.reshape(-1, 6), atol=1e-5)


def test_native_grid_is_not_interpolated():
    net = DinoBackbone(img_size=518, patch_size=14, dim=6, depth=1, num_heads=2, num_register_tokens=4)
    assert net.positional_embedding(37, 37) is net.pos_embed


def test_patch_tokens_shape_at_224_wide():
    torch.manual_seed(0)
    net = DinoBackbone(img_size=518, patch_size=14, dim=8, depth=1, num_heads=2, num_register_tokens=4).eval()
    out = net(torch.rand(3, 3, 154, 224))
    assert out.shape == (3, 11 * 16, 8)
    assert math.isfinite(out.abs().sum().item())
