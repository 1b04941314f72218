# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Training curves
#
# Plots the JSONL metrics that `distill train` writes (`metrics.jsonl`: one line per logged step with `step`,
# `loss`, the loss terms `loss_*`, `psnr`, `consistency_psnr` with a teacher, `lr`, `grad_norm`, `seconds`).
#
# Environment variables: `TRAINING_LOG`: one or more `metrics.jsonl` files or run folders, separated by
# `os.pathsep` (`:`), compared on the same axes. Without it a tiny run (`configs/tiny_nvs.yaml`, `TRAINING_STEPS`
# steps, default 12, on a procedural scene rendered here) trains into a temporary folder. `NOTEBOOK_OUT`: where
# figures are saved.

# %%
import json
import math
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

from distill.errors import DistillError

# the repository's configs/ (the kernel may start in notebooks/ or in the repository root)
CONFIG = next((p / "configs" / "tiny_nvs.yaml" for p in (Path.cwd(), *Path.cwd().parents)
               if (p / "configs" / "tiny_nvs.yaml").is_file()), None)
out_dir = Path(os.environ.get("NOTEBOOK_OUT") or tempfile.mkdtemp(prefix="nb-training-"))
out_dir.mkdir(parents=True, exist_ok=True)
logs = [Path(p) for p in os.environ.get("TRAINING_LOG", "").split(os.pathsep) if p]

# %% [markdown]
# ## A tiny run when no log is given
# Two procedural scenes, six views each at 28 px, rendered by GL; two source views and one target per sample.

# %%
if not logs:
    import torch

    from distill.config import load_config
    from distill.data import make_scene, write_scene_dataset
    from distill.train import train
    from renderers import GLRenderer

    work = Path(tempfile.mkdtemp(prefix="nb-train-"))
    for seed in range(2):
        proc = make_scene(seed, num_objects=2, unlit=True, texture_size=64)
        cams = proc.orbit(6, 28, 28, elevation_deg=30.0, start_deg=15.0 * seed)
        res = GLRenderer().render(proc.scene, cams)
        write_scene_dataset(work / "data" / f"scene_{seed:04d}", res.rgb, cams, res.depth, res.mask)
    steps = int(os.environ.get("TRAINING_STEPS", "12"))
    cfg = load_config(CONFIG, [  # without the file: TrainConfig's defaults (VGGTNVS tiny) 
        f"data.path={work / 'data'}", f"out={work / 'run'}", f"steps={steps}", "batch_size=1",
        f"checkpoint_every={steps}", "log_every=1", "device=cpu", "amp=false", "threads=1",
        "data.source_views=2", "data.target_views=1", "optim.warmup_steps=3", "optim.lr=1e-3",
        "loss.ssim_window=5", "model.kind=nvs", "model.config=tiny"])
    torch.manual_seed(0)
    train(cfg, progress=False)
    logs = [work / "run"]

# %% [markdown]
# ## Read the logs

# %%
def read_metrics(path: Path) -> list[dict]:
    """The records of a metrics.jsonl (or a run folder holding one); a torn last line is skipped."""
    f = path / "metrics.jsonl" if path.is_dir() else path
    if not f.is_file():
        raise DistillError(f"TRAINING_LOG={path}: no metrics.jsonl there; point it at a `distill train` out folder "
                           "or its metrics.jsonl")
    rows = []
    for line in f.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    if not rows:
        raise DistillError(f"{f}: holds no metric lines; train for at least log_every steps first")
    return rows


runs = {(p.parent.name if p.name == "metrics.jsonl" else p.name) or str(p): read_metrics(p) for p in logs}
keys = sorted({k for rows in runs.values() for r in rows for k, v in r.items()
               if k != "step" and isinstance(v, (int, float))},
              key=lambda k: (not k.startswith("loss"), k != "loss", k))
for name, rows in runs.items():
    last = rows[-1]
    print(f"{name}: {len(rows)} records, last step {last['step']}: "
          + ", ".join(f"{k}={last[k]:.4g}" for k in keys if k in last))

# %% [markdown]
# ## Every logged metric against step (thin: raw; thick: exponential moving average)

# %%
def ema(values, alpha=0.3):
    out, m = [], None
    for v in values:
        m = v if m is None else alpha * v + (1 - alpha) * m
        out.append(m)
    return out


ncol = 3
nrow = math.ceil(len(keys) / ncol)
fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.8 * nrow), squeeze=False)
for ax, key in zip(axes.flat, keys):
    for i, (name, rows) in enumerate(runs.items()):
        pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
        if not pts:
            continue
        steps_, vals = zip(*pts)
        ax.plot(steps_, vals, color=f"C{i}", lw=0.8, alpha=0.4)
        ax.plot(steps_, ema(vals), color=f"C{i}", lw=2.0, label=name)
    if key.startswith("loss") or key in ("grad_norm", "lr"):
        if all(v > 0 for rows in runs.values() for r in rows for v in [r.get(key, 1.0)]
               if isinstance(v, (int, float))):
            ax.set_yscale("log")
    ax.set_title(key, fontsize=9)
    ax.set_xlabel("step")
    ax.grid(True, alpha=0.3)
for ax in list(axes.flat)[len(keys):]:
    ax.axis("off")
axes.flat[0].legend(fontsize=8)
fig.tight_layout()
fig.savefig(out_dir / "curves.png", dpi=90)
plt.show()

# %% [markdown]
# ## Throughput: seconds per step

# %%
for name, rows in runs.items():
    secs = sorted(r["seconds"] for r in rows if "seconds" in r)
    if secs:
        print(f"{name}: median {secs[len(secs) // 2]:.3f} s/step, fastest {secs[0]:.3f}, slowest {secs[-1]:.3f}")
