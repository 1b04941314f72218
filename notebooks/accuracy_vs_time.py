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
# # Accuracy against time
#
# Reads a `distill bench tradeoff` CSV and asks what each setting buys: the Pareto fronts of time against
# PSNR / SSIM, how PSNR converges with spp per integrator, and the fastest setting that reaches a target PSNR.
#
# Inputs (environment variables, so the test suite can run this headless):
# - `TRADEOFF_CSV`: a `tradeoff.csv`. Without it the sweep runs here into a temporary folder, with the
#   bench options in `TRADEOFF_ARGS` (default `--quick`, under a minute on 2 cores), into `TRADEOFF_OUT`
#   when set.
# - `NOTEBOOK_OUT`: where figures are saved (default: a temporary folder).

# %%
import math
import os
import shlex
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt  # in a kernel: the inline backend, headless

from distill.bench import tradeoff

out_dir = Path(os.environ.get("NOTEBOOK_OUT") or tempfile.mkdtemp(prefix="nb-accuracy-"))
out_dir.mkdir(parents=True, exist_ok=True)
csv_path = os.environ.get("TRADEOFF_CSV")
if not csv_path:
    import argparse

    parser = argparse.ArgumentParser()
    tradeoff.add_arguments(parser)
    sweep_dir = Path(os.environ.get("TRADEOFF_OUT") or tempfile.mkdtemp(prefix="tradeoff-"))
    args = parser.parse_args(shlex.split(os.environ.get("TRADEOFF_ARGS", "--quick"))
                             + ["--out", str(sweep_dir), "--no-progress"])
    settings = tradeoff.settings_from_args(args)
    print(tradeoff.command_for(settings))
    rows, refs = tradeoff.sweep(settings, progress=False)
    csv_path = tradeoff.write_outputs(rows, refs, settings, sweep_dir)["csv"]
rows = tradeoff.read_csv(csv_path)
print(f"{len(rows)} rows from {csv_path}")

# %% [markdown]
# ## The Pareto figure (as `distill bench tradeoff` draws it)

# %%
fig = tradeoff.plot(rows)
fig.savefig(out_dir / "pareto.png", dpi=90)
plt.show()

# %% [markdown]
# ## PSNR against spp, per integrator and resolution
# Monte Carlo noise falls as 1/sqrt(spp), so an unbiased integrator gains about 3 dB per doubling of spp until
# its bias (missing bounces, missing shadows) or the reference's own noise caps it.

# %%
render = [r for r in rows if r["axis"] == "render" and r["renderer"] == "mitsuba"]
if render:
    scenes = sorted({r["scene"] for r in render})
    fig, axes = plt.subplots(1, len(scenes), figsize=(5 * len(scenes), 3.6), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        for size in sorted({r["size"] for r in render if r["scene"] == scene}):
            for key in sorted({(r["integrator"], r["max_depth"]) for r in render if r["scene"] == scene}):
                pts = sorted((r["spp"], r["psnr"]) for r in render if r["scene"] == scene and r["size"] == size
                             and (r["integrator"], r["max_depth"]) == key)
                label = f"{key[0]}" + (f" d={key[1]}" if key[0] == "path" else "") + f", {size} px"
                ax.plot(*zip(*pts), marker="o", label=label)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("spp")
        ax.set_ylabel("PSNR (dB)")
        ax.set_title(scene)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "psnr_vs_spp.png", dpi=90)
    plt.show()

# %% [markdown]
# ## The fastest setting that reaches a target PSNR
# Per render group (scene, size): for each target, the cheapest point at or above it, and how much faster it
# is than the most accurate point of the group.

# %%
targets = (25.0, 30.0, 35.0, 40.0)
lines = ["| scene | size | target dB | fastest setting | time s | PSNR | x faster than best-PSNR point |",
         "|---|---|---|---|---|---|---|"]
groups = sorted({(r["scene"], r["size"]) for r in rows if r["axis"] == "render"})
for scene, size in groups:
    g = [r for r in rows if r["axis"] == "render" and (r["scene"], r["size"]) == (scene, size)
         and math.isfinite(r["psnr"])]
    top = max(g, key=lambda r: r["psnr"])
    for target in targets:
        ok = [r for r in g if r["psnr"] >= target]
        if not ok:
            lines.append(f"| {scene} | {size} | {target:.0f} | none reaches it | | | |")
            continue
        best = min(ok, key=lambda r: r["time_s"])
        lines.append(f"| {scene} | {size} | {target:.0f} | {best['setting']} | {best['time_s']:.3f} | "
                     f"{best['psnr']:.2f} | {top['time_s'] / best['time_s']:.1f} |")
print("\n".join(lines))

# %% [markdown]
# ## Geometry and texture budget of a bake, and the model's cost per generated view

# %%
bake = [r for r in rows if r["axis"] == "bake"]
model = [r for r in rows if r["axis"] == "model"]
if bake:
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for faces in sorted({r["faces"] for r in bake}):
        pts = sorted((r["texture"], r["psnr"]) for r in bake if r["faces"] == faces)
        ax.plot(*zip(*pts), marker="o", label=f"{faces} faces")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("texture size (texels a side)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "bake_budget.png", dpi=90)
    plt.show()
for r in model:
    print(f"{r['setting']:>20}: {r['time_s']:.3f} s per generated view at {r['size']} px ({r['note']})")
