"""Camera head: iterative refinement of a 9-number pose encoding per frame from the camera tokens."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .layers import Block, Mlp

POSE_ENCODING_DIM = 9  # translation (3), quaternion XYZW (4), fov_h, fov_w


class CameraHead(nn.Module):
    """A small transformer over the frames' camera tokens, modulated (adaLN: shift, scale, gate) by an
    embedding of the current estimate; each iteration adds a delta. FoVs pass through ReLU."""

    def __init__(self, dim_in: int, trunk_depth: int = 4, num_heads: int = 16, mlp_ratio: float = 4.0,
                 init_values: float = 0.01) -> None:
        super().__init__()
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads, mlp_ratio, init_values=init_values)
                                     for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_ENCODING_DIM))
        self.embed_pose = nn.Linear(POSE_ENCODING_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_ENCODING_DIM)

    def forward(self, tokens: Tensor, iterations: int = 4) -> list[Tensor]:
        """tokens [B, S, P, C] of the last aggregator layer -> one pose encoding [B, S, 9] per iteration.

        Differentiable; each iteration's input estimate is detached (no backprop through iterations)."""
        pose_tokens = self.token_norm(tokens[:, :, 0])
        b, s, _ = pose_tokens.shape
        estimate = None
        encodings = []
        for _ in range(iterations):
            if estimate is None:
                conditioning = self.embed_pose(self.empty_pose_tokens.expand(b, s, -1))
            else:
                conditioning = self.embed_pose(estimate.detach())
            shift, scale, gate = self.poseLN_modulation(conditioning).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            estimate = delta if estimate is None else estimate.detach() + delta
            encodings.append(torch.cat((estimate[..., :7], F.relu(estimate[..., 7:])), dim=-1))
        return encodings
