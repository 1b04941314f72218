"""Track head: DPT features at half resolution, then a CoTracker-style tracker that refines query-point
tracks through all frames with a correlation pyramid and a space-time update transformer."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .dpt_head import DPTHead
from .layers import Mlp


def _attend(attn: nn.MultiheadAttention, q: Tensor, kv: Tensor) -> Tensor:
    # Called as the release calls it in eval (need_weights=True), which keeps its outputs bit for bit; in
    # training need_weights=False lets PyTorch use scaled_dot_product_attention instead of explicit weights.
    return attn(q, kv, kv, need_weights=not attn.training)[0]


class AttnBlock(nn.Module):
    """x = norm1(x); x = x + attn(x); x + mlp(norm2(x)). (The residual starts after the norm, as released.)"""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = self.norm1(x)
        x = x + _attend(self.attn, x, x)
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    """Like AttnBlock, attending from x to a normalised context."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = self.norm1(x)
        x = x + _attend(self.cross_attn, x, self.norm_context(context))
        return x + self.mlp(self.norm2(x))


class UpdateFormer(nn.Module):
    """Alternates attention along time (per track) and across tracks through a few learned virtual tracks."""

    def __init__(self, depth: int, input_dim: int, hidden: int, num_heads: int, output_dim: int,
                 num_virtual_tracks: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.input_norm = nn.LayerNorm(input_dim)
        self.input_transform = nn.Linear(input_dim, hidden)
        self.output_norm = nn.LayerNorm(hidden)
        self.flow_head = nn.Linear(hidden, output_dim)
        self.num_virtual_tracks = num_virtual_tracks
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden))  # sic: checkpoint name
        self.time_blocks = nn.ModuleList(AttnBlock(hidden, num_heads, mlp_ratio) for _ in range(depth))
        self.space_virtual_blocks = nn.ModuleList(AttnBlock(hidden, num_heads, mlp_ratio) for _ in range(depth))
        self.space_point2virtual_blocks = nn.ModuleList(CrossAttnBlock(hidden, num_heads, mlp_ratio)
                                                        for _ in range(depth))
        self.space_virtual2point_blocks = nn.ModuleList(CrossAttnBlock(hidden, num_heads, mlp_ratio)
                                                        for _ in range(depth))
        nn.init.trunc_normal_(self.flow_head.weight, std=0.001)
        nn.init.zeros_(self.flow_head.bias)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, N, S, input_dim] -> [B, N, S, output_dim]."""
        tokens = self.input_transform(self.input_norm(x))
        init = tokens
        b, n, s, c = tokens.shape
        v = self.num_virtual_tracks
        tokens = torch.cat((tokens, self.virual_tracks.repeat(b, 1, s, 1)), dim=1)
        for time_block, virtual_block, p2v, v2p in zip(self.time_blocks, self.space_virtual_blocks,
                                                      self.space_point2virtual_blocks,
                                                      self.space_virtual2point_blocks):
            tokens = time_block(tokens.reshape(b * (n + v), s, c)).reshape(b, n + v, s, c)
            space = tokens.permute(0, 2, 1, 3).reshape(b * s, n + v, c)
            points, virtual = space[:, :n], space[:, n:]
            virtual = virtual_block(v2p(virtual, points))
            points = p2v(points, virtual)
            tokens = torch.cat((points, virtual), dim=1).reshape(b, s, n + v, c).permute(0, 2, 1, 3)
        return self.flow_head(self.output_norm(tokens[:, :n] + init))


def _sample(maps: Tensor, xy: Tensor, padding_mode: str) -> Tensor:
    """Bilinear sample maps [M, C, H, W] at pixel coords xy [M, h, w, 2] (x, y; pixel centres at integers)
    -> [M, C, h, w]."""
    hh, ww = maps.shape[-2:]
    scale = torch.tensor([2 / max(ww - 1, 1), 2 / max(hh - 1, 1)], device=xy.device, dtype=maps.dtype)
    grid = xy.to(maps.dtype) * scale - 1
    return F.grid_sample(maps, grid, align_corners=True, padding_mode=padding_mode)


def _sample_points(maps: Tensor, xy: Tensor) -> Tensor:
    """maps [B, C, H, W], xy [B, N, 2] -> [B, N, C] (border padding)."""
    return _sample(maps, xy[:, :, None], "border")[..., 0].transpose(1, 2)


def _sincos_grid(dim: int, rows: int, cols: int) -> Tensor:
    """2D sin-cos embedding of integer pixel positions, x half first: [1, dim, rows, cols]."""
    omega = torch.arange(dim // 4, dtype=torch.float64) / (dim / 4.0)
    omega = 1.0 / 10000 ** omega

    def embed(v: Tensor) -> Tensor:
        angles = v.double()[:, None] * omega
        return torch.cat((angles.sin(), angles.cos()), dim=-1).float()

    ex = embed(torch.arange(cols, dtype=torch.float32))[None].expand(rows, cols, -1)
    ey = embed(torch.arange(rows, dtype=torch.float32))[:, None].expand(rows, cols, -1)
    return torch.cat((ex, ey), dim=-1).permute(2, 0, 1)[None]


def _flow_embedding(flow: Tensor, channels: int) -> Tensor:
    """Interleaved sin/cos of x then y with frequencies 0, 1000/C * 2, ...: [..., 2] -> [..., 2*channels]."""
    freq = torch.arange(0, channels, 2, device=flow.device, dtype=torch.float32) * (1000.0 / channels)
    parts = []
    for coord in (flow[..., 0:1], flow[..., 1:2]):
        angles = coord * freq
        parts.append(torch.stack((angles.sin(), angles.cos()), dim=-1).flatten(-2))
    return torch.cat(parts, dim=-1)


class Tracker(nn.Module):
    """Iteratively moves each query point's position in every frame; frame 0 holds the queries."""

    def __init__(self, latent_dim: int = 128, stride: int = 2, corr_levels: int = 7, corr_radius: int = 4,
                 hidden: int = 384, depth: int = 6, num_heads: int = 8, num_virtual_tracks: int = 64,
                 max_scale: float = 518.0) -> None:
        super().__init__()
        self.stride = stride
        self.latent_dim = latent_dim
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.max_scale = max_scale
        self.corr_mlp = Mlp(corr_levels * (2 * corr_radius + 1) ** 2, hidden, latent_dim)
        self.transformer_dim = 3 * latent_dim + 4
        self.query_ref_token = nn.Parameter(torch.randn(1, 2, self.transformer_dim))
        self.updateformer = UpdateFormer(depth, self.transformer_dim, hidden, num_heads, latent_dim + 2,
                                         num_virtual_tracks)
        self.fmap_norm = nn.LayerNorm(latent_dim)
        self.ffeat_norm = nn.GroupNorm(1, latent_dim)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent_dim, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(latent_dim, 1))

    def _correlation(self, pyramid: list[Tensor], feats: Tensor, coords: Tensor) -> Tensor:
        """Correlation of feats [B, S, N, C] with each pyramid level around coords [B, S, N, 2]:
        [B, S, N, levels * (2r+1)^2]."""
        b, s, n, c = feats.shape
        r = self.corr_radius
        offsets = torch.linspace(-r, r, 2 * r + 1, device=coords.device, dtype=coords.dtype)
        # the release's window: its first axis steps x, its second steps y
        window = torch.stack(torch.meshgrid(offsets, offsets, indexing="ij"), dim=-1)
        out = []
        for level, fmaps in enumerate(pyramid):
            h, w = fmaps.shape[-2:]
            corr = torch.matmul(feats, fmaps.reshape(b, s, c, h * w)) / math.sqrt(c)
            xy = coords.reshape(b * s * n, 1, 1, 2) / 2 ** level + window[None]
            sampled = _sample(corr.reshape(b * s * n, 1, h, w), xy, "zeros")
            out.append(sampled.reshape(b, s, n, -1))
        return torch.cat(out, dim=-1)

    def forward(self, query_points: Tensor, fmaps: Tensor, iterations: int = 4):
        """query_points [B, N, 2] pixels of frame 0; fmaps [B, S, C, h, w] at 1/stride resolution.

        Returns (tracks per iteration, each [B, S, N, 2] pixels; vis [B, S, N]; conf [B, S, N]), both in
        (0, 1). Differentiable with respect to the features; positions are detached between iterations.
        """
        b, n, _ = query_points.shape
        _, s, c, h, w = fmaps.shape
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        queries = query_points / float(self.stride)
        coords = queries.reshape(b, 1, n, 2).repeat(1, s, 1, 1)
        query_feats = _sample_points(fmaps[:, 0], coords[:, 0])  # [B, N, C]
        track_feats = query_feats[:, None].repeat(1, s, 1, 1)  # [B, S, N, C]

        pyramid = [fmaps]
        for _ in range(self.corr_levels - 1):
            prev = pyramid[-1]
            down = F.avg_pool2d(prev.reshape(b * s, c, *prev.shape[-2:]), kernel_size=2, stride=2)
            pyramid.append(down.reshape(b, s, c, *down.shape[-2:]))

        pos = _sincos_grid(self.transformer_dim, h, w).to(fmaps.device, fmaps.dtype)
        query_pos = _sample_points(pos.expand(b, -1, -1, -1), coords[:, 0]).reshape(b * n, 1, -1)
        ref = torch.cat((self.query_ref_token[:, :1], self.query_ref_token[:, 1:].expand(-1, s - 1, -1)), dim=1)

        tracks = []
        for _ in range(iterations):
            coords = coords.detach()
            corr = self._correlation(pyramid, track_feats, coords)
            corr = self.corr_mlp(corr.permute(0, 2, 1, 3).reshape(b * n, s, -1))
            flows = (coords - coords[:, :1]).permute(0, 2, 1, 3).reshape(b * n, s, 2)
            flow_emb = torch.cat((_flow_embedding(flows, self.latent_dim // 2),
                                  flows / self.max_scale, flows / self.max_scale), dim=-1)
            feats = track_feats.permute(0, 2, 1, 3).reshape(b * n, s, c)
            x = torch.cat((flow_emb, corr, feats), dim=-1) + query_pos + ref.to(flows.dtype)
            delta = self.updateformer(x.reshape(b, n, s, -1)).reshape(b * n, s, -1)
            feats = feats.reshape(-1, c) + self.ffeat_updater(self.ffeat_norm(delta[..., 2:].reshape(-1, c)))
            track_feats = feats.reshape(b, n, s, c).permute(0, 2, 1, 3)
            coords = coords + delta[..., :2].reshape(b, n, s, 2).permute(0, 2, 1, 3)
            coords = torch.cat((queries[:, None], coords[:, 1:]), dim=1)  # frame 0 stays at the query
            tracks.append(coords * self.stride)

        vis = torch.sigmoid(self.vis_predictor(track_feats).squeeze(-1))
        conf = torch.sigmoid(self.conf_predictor(track_feats).squeeze(-1))
        return tracks, vis, conf


class TrackHead(nn.Module):
    """DPT feature extractor (no positional embedding, half resolution) followed by the Tracker."""

    def __init__(self, dim_in: int, patch_size: int = 14, features: int = 128, iterations: int = 4,
                 stride: int = 2, corr_levels: int = 7, corr_radius: int = 4, hidden: int = 384,
                 depth: int = 6, num_heads: int = 8, num_virtual_tracks: int = 64,
                 out_channels: tuple[int, ...] = (256, 512, 1024, 1024), layers: tuple[int, ...] = (4, 11, 17, 23),
                 chunk_frames: int = 8) -> None:
        super().__init__()
        self.iterations = iterations
        self.feature_extractor = DPTHead(dim_in, patch_size, features=features, out_channels=out_channels,
                                         layers=layers, pos_embed=False, feature_only=True, down_ratio=2,
                                         chunk_frames=chunk_frames)
        self.tracker = Tracker(features, stride, corr_levels, corr_radius, hidden, depth, num_heads,
                               num_virtual_tracks)

    def forward(self, layers: list[Tensor | None], images: Tensor, patch_start_idx: int, query_points: Tensor):
        """query_points [B, N, 2] in pixels of frame 0 -> (tracks list of [B, S, N, 2], vis [B, S, N],
        conf [B, S, N])."""
        fmaps = self.feature_extractor(layers, images, patch_start_idx)
        return self.tracker(query_points, fmaps, self.iterations)
