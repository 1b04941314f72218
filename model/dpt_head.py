"""DPT head: fuses four aggregator layers into a dense map at image resolution (depth, points, features)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# F.interpolate's index arithmetic overflows past this many output elements; split the batch beyond it
_INTERPOLATE_LIMIT = 1610612736
# exp() of fp32 overflows above ~88.7; clamping there changes no finite output
_EXP_MAX = 88.0


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    n = size[0] * size[1] * x.shape[0] * x.shape[1]
    if n <= _INTERPOLATE_LIMIT:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    chunks = x.chunk(n // _INTERPOLATE_LIMIT + 1, dim=0)
    return torch.cat([F.interpolate(c, size=size, mode="bilinear", align_corners=True) for c in chunks])


def _uv_embedding(channels: int, rows: int, cols: int, aspect: float, dtype, device) -> Tensor:
    """Sinusoidal embedding of a centred, diagonal-normalised grid (x then y halves): [channels, rows, cols]."""
    diag = (aspect ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (cols - 1) / cols, span_x * (cols - 1) / cols, cols, dtype=dtype, device=device)
    ys = torch.linspace(-span_y * (rows - 1) / rows, span_y * (rows - 1) / rows, rows, dtype=dtype, device=device)
    quarter = channels // 4
    omega = torch.arange(quarter, dtype=torch.float64, device=device) / quarter
    omega = 1.0 / 100.0 ** omega

    def embed(v: Tensor) -> Tensor:  # [n] -> [n, channels/2]
        angles = v.double()[:, None] * omega
        return torch.cat((angles.sin(), angles.cos()), dim=-1).float()

    ex = embed(xs)[None, :, :].expand(rows, cols, -1)
    ey = embed(ys)[:, None, :].expand(rows, cols, -1)
    return torch.cat((ex, ey), dim=-1).permute(2, 0, 1).to(dtype)


def _activate(x: Tensor, kind: str) -> Tensor:
    if kind == "exp":
        return torch.exp(x.clamp(max=_EXP_MAX))
    if kind == "inv_log":  # sign(x) * (exp(|x|) - 1)
        return torch.sign(x) * torch.expm1(x.abs().clamp(max=_EXP_MAX))
    if kind == "expp1":
        return 1.0 + torch.exp(x.clamp(max=_EXP_MAX))
    raise ValueError(f"unknown activation {kind!r}")


class ResidualConvUnit(nn.Module):
    """y = relu(x); conv2(relu(conv1(y))) + y. (The release's in-place ReLU makes the skip carry relu(x).)"""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(x)
        return self.conv2(F.relu_(self.conv1(y))).add_(y)


class FeatureFusionBlock(nn.Module):
    """Adds a refined skip feature (if any), refines, upsamples (to `size` or x2) and mixes with a 1x1 conv."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (int(x.shape[-2] * 2), int(x.shape[-1] * 2))
        return self.out_conv(_resize(x, size))


class DPTHead(nn.Module):
    """Dense prediction from the patch tokens of four aggregator layers.

    With `feature_only` it returns a feature map (the track head's extractor); otherwise `output_dim - 1`
    activated channels and an activated confidence. Frames run in chunks of `chunk_frames` so that the
    full-resolution activations of only a few frames are alive at once.
    """

    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 4, activation: str = "inv_log",
                 conf_activation: str = "expp1", features: int = 256,
                 out_channels: tuple[int, ...] = (256, 512, 1024, 1024), layers: tuple[int, ...] = (4, 11, 17, 23),
                 pos_embed: bool = True, feature_only: bool = False, down_ratio: int = 1,
                 chunk_frames: int = 8) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.activation = activation
        self.conf_activation = conf_activation
        self.pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.layers = tuple(layers)
        self.chunk_frames = chunk_frames
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, oc, 1) for oc in out_channels)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = nn.Module()
        for i, oc in enumerate(out_channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(oc, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FeatureFusionBlock(features)
        self.scratch.refinenet2 = FeatureFusionBlock(features)
        self.scratch.refinenet3 = FeatureFusionBlock(features)
        self.scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        if feature_only:
            self.scratch.output_conv1 = nn.Conv2d(features, features, 3, padding=1)
        else:
            self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
            self.scratch.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(32, output_dim, 1))

    def forward(self, layers: list[Tensor | None], images: Tensor, patch_start_idx: int):
        """layers: aggregator outputs, each [B, S, P, 2C]; images [B, S, 3, H, W].

        Returns features [B, S, F, H/down, W/down] (feature_only), or (values [B, S, H, W, output_dim-1],
        conf [B, S, H, W]). Runs in fp32 whatever the tokens' dtype; differentiable.
        """
        s = images.shape[1]
        step = self.chunk_frames if self.chunk_frames else s
        results = [self._frames(layers, images, patch_start_idx, i, min(i + step, s)) for i in range(0, s, step)]
        if self.feature_only:
            return torch.cat(results, dim=1) if len(results) > 1 else results[0]
        values = torch.cat([r[0] for r in results], dim=1) if len(results) > 1 else results[0][0]
        conf = torch.cat([r[1] for r in results], dim=1) if len(results) > 1 else results[0][1]
        return values, conf

    def _add_pos(self, x: Tensor, aspect: float) -> Tensor:
        """x [N, C, h, w] (a fresh tensor of this head's: updated in place) + the scaled uv embedding."""
        return x.add_(0.1 * _uv_embedding(x.shape[1], x.shape[2], x.shape[3], aspect, x.dtype, x.device)[None])

    def _frames(self, layers, images: Tensor, patch_start_idx: int, start: int, stop: int):
        b, _, _, h, w = images.shape
        s = stop - start
        rows, cols = h // self.patch_size, w // self.patch_size
        feats = []
        for i, layer in enumerate(self.layers):
            x = layers[layer][:, start:stop, patch_start_idx:].float()
            x = self.norm(x.reshape(b * s, rows * cols, x.shape[-1]))
            x = x.permute(0, 2, 1).reshape(b * s, -1, rows, cols)
            x = self.projects[i](x)
            if self.pos_embed:
                x = self._add_pos(x, w / h)
            feats.append(self.resize_layers[i](x))
        sc = self.scratch
        l1, l2, l3, l4 = (getattr(sc, f"layer{i + 1}_rn")(f) for i, f in enumerate(feats))
        del feats
        out = sc.refinenet4(l4, size=l3.shape[2:])
        out = sc.refinenet3(out, l3, size=l2.shape[2:])
        out = sc.refinenet2(out, l2, size=l1.shape[2:])
        del l2, l3, l4
        out = sc.refinenet1(out, l1)
        del l1
        out = sc.output_conv1(out)
        size = (int(rows * self.patch_size / self.down_ratio), int(cols * self.patch_size / self.down_ratio))
        out = _resize(out, size)
        if self.pos_embed:
            out = self._add_pos(out, w / h)
        if self.feature_only:
            return out.reshape(b, s, *out.shape[1:])
        out = sc.output_conv2(out).permute(0, 2, 3, 1)  # [B*S, H, W, output_dim]
        values = _activate(out[..., :-1], self.activation)
        conf = _activate(out[..., -1], self.conf_activation)
        return values.reshape(b, s, *values.shape[1:]), conf.reshape(b, s, *conf.shape[1:])
