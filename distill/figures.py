"""The report's matplotlib figures, drawn on an Agg canvas (no display, no pyplot state): colour bars, per-pixel
error and depth maps on a fixed scale, and the per-view PSNR plot along the camera path."""
from __future__ import annotations

import io
import math
from typing import Sequence

import numpy as np
import torch

ERROR_MAX = 0.25   # top of the error heatmaps' scale: |rendered - truth| per pixel, mean over RGB, in [0, 1]
ERROR_CMAP = "inferno"
DEPTH_CMAP = "turbo_r"  # near = red, as the source views' depth maps have always been shown


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})  # no version stamp: the same run, the same bytes
    return buf.getvalue()


def scalar_map(x: torch.Tensor, lo: float, hi: float, cmap: str, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[H, W] values -> [H, W, 3] colours of `cmap` on the fixed scale lo..hi (clipped), black where not valid."""
    from matplotlib import colormaps

    t = ((x.detach().float().cpu() - lo) / max(hi - lo, 1e-12)).clamp(0, 1)
    rgb = torch.from_numpy(colormaps[cmap](t.numpy())[..., :3]).float()
    return rgb if valid is None else torch.where(valid.cpu()[..., None], rgb, torch.zeros(3))


def error_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a, b [H, W, 3] in [0, 1] -> [H, W] |a - b| averaged over the three channels (0..1)."""
    return (a.detach().float().cpu() - b.detach().float().cpu()).abs().mean(-1)


def depth_range(depth: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """One scale for every depth map shown: the 2nd..98th percentile of the valid depths (0, 1 without any)."""
    v = depth[valid].float()
    if not v.numel():
        return 0.0, 1.0
    v = v[:: max(1, v.numel() // 1_000_000)]
    lo, hi = float(torch.quantile(v, 0.02)), float(torch.quantile(v, 0.98))
    return (lo, hi) if hi > lo else (lo, lo + 1e-6)


def colorbar_png(lo: float, hi: float, cmap: str, label: str, width_px: int = 240, clipped_top: bool = False) -> bytes:
    """A horizontal colour bar of `cmap` from lo to hi with ticks and `label` (units): PNG bytes."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, 0.62), dpi=dpi)
    ax = fig.add_axes((0.05, 0.6, 0.9, 0.3))
    bar = fig.colorbar(ScalarMappable(Normalize(lo, hi), cmap), cax=ax, orientation="horizontal",
                       extend="max" if clipped_top else "neither")
    bar.ax.tick_params(labelsize=8, length=2, pad=1)
    bar.set_label(label, fontsize=8, labelpad=1)
    return _png(fig)


PSNR_PLOT_WIDE = (8.0, 3.0)     # inches at 100 dpi: 800 x 300 px, shown at its size on wide screens
PSNR_PLOT_NARROW = (4.0, 3.2)   # 400 x 320 px for phones (390 px): the wide one scaled down there has 5 px text


def psnr_plot_png(n_views: int, series: Sequence[tuple[str, Sequence[int], Sequence[float], str]],
                  title: str = "", size: tuple[float, float] = PSNR_PLOT_WIDE) -> bytes:
    """PSNR (dB) against the index of the novel camera along the path: series of (label, indices, values, style),
    style "line" (every view) or "points" (the few views with truth). Non-finite values are left out. `size`:
    (width, height) in inches at 100 dpi (PSNR_PLOT_NARROW for narrow screens; the legend goes to one column)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100, layout="constrained")
    ax = fig.add_subplot()
    markers = iter("osD^v")
    drawn = 0
    for label, idx, values, style in series:
        pts = [(int(i), float(v)) for i, v in zip(idx, values) if v is not None and math.isfinite(float(v))]
        if not pts:
            continue
        x, y = np.array(pts).T
        if style == "line":
            ax.plot(x, y, "-", lw=1.4, marker=".", ms=4, label=label)
        else:
            ax.plot(x, y, linestyle="none", marker=next(markers), ms=7, label=label)
        drawn += 1
    ax.set_xlim(-0.5, max(n_views - 1, 1) + 0.5)
    ax.set_xlabel("novel camera index along the path", fontsize=9)
    ax.set_ylabel("PSNR (dB)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    if drawn:
        fig.legend(fontsize=8, loc="outside lower center", ncols=2 if size[0] >= 6 else 1, frameon=False)
    return _png(fig)
