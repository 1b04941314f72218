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
# # Consistency of generated views
#
# Where does a generated view disagree with what the geometry says the target camera sees? A tiny scene is
# rendered from a few cameras; `model.nvs.VGGTNVS` generates a target view from the others, and
# `distill.teacher.ReprojectionTeacher` (oracle geometry: the source views' true depth, meshed and rendered at
# the target camera) gives the teacher render. Per-pixel errors are split into regions:
# - **visible**: the teacher's valid pixels (seen by a source view, away from silhouettes and depth edges),
# - **edge**: seen by the teacher, but on a silhouette or depth edge band it does not trust,
# - **disoccluded**: the target sees the scene there but no source view does (the teacher has nothing),
# - **background**: the target sees nothing.
#
# Environment variables: `CONSISTENCY_MODEL` (a VGGTNVS checkpoint folder; default: the `tiny` config with
# seeded random weights, trained here for `CONSISTENCY_STEPS` steps, default 20), `CONSISTENCY_SIZE` (image
# side, a multiple of 14, default 56), `NOTEBOOK_OUT` (where figures are saved).

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from distill import losses
from distill.data import make_scene
from distill.teacher import ReprojectionTeacher
from distill.data.sampling import Scene as TrainScene, ViewSampler, collate, make_sample
from model.nvs import VGGTNVS
from renderers import GLRenderer

SEED = 0
SIZE = int(os.environ.get("CONSISTENCY_SIZE", "56"))
STEPS = int(os.environ.get("CONSISTENCY_STEPS", "20"))
CHECKPOINT = os.environ.get("CONSISTENCY_MODEL", "")
out_dir = Path(os.environ.get("NOTEBOOK_OUT") or tempfile.mkdtemp(prefix="nb-consistency-"))
out_dir.mkdir(parents=True, exist_ok=True)
torch.manual_seed(SEED)
torch.set_num_threads(1)  # tiny tensors: one thread is as fast, and steady on a shared CPU

# %% [markdown]
# ## A tiny scene seen from six cameras on an orbit
# Views 0 and 2 are the sources, view 1 (between them) the target; the other views train the model briefly.

# %%
proc = make_scene(SEED, num_objects=3, unlit=True, texture_size=128)
cams = proc.orbit(6, SIZE, SIZE, elevation_deg=30.0)
res = GLRenderer(supersample=3).render(proc.scene, cams)
c2w = torch.eye(4, dtype=torch.float64).repeat(len(cams), 1, 1)
c2w[:, :3] = cams.cam_from_world.double()
scene = TrainScene("orbit", res.rgb.permute(0, 3, 1, 2).contiguous(), cams.K.double(), c2w, res.depth)
SOURCES, TARGET = [0, 2], 1
batch = collate([make_sample(scene, SOURCES + [TARGET], source_views=len(SOURCES))], torch.device("cpu"))

# %% [markdown]
# ## The model: a checkpoint, or `tiny` trained for a few steps on the other view triples

# %%
if CHECKPOINT:
    model = VGGTNVS.from_pretrained(CHECKPOINT)
else:
    model = VGGTNVS("tiny")
    train_scene = TrainScene("train", *(t[[i for i in range(len(cams)) if i != TARGET]]
                                        for t in (scene.images, scene.K, scene.cam_from_world, scene.depth)))
    sampler = ViewSampler([len(train_scene.images)], 3, seed=SEED)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    curve = []
    for step in range(STEPS):
        (i, views), = sampler.draw(1)
        b = collate([make_sample(train_scene, views, source_views=2)], torch.device("cpu"))
        out = model(b["images"], target_cameras=(b["target_K"], b["target_cam_from_world"]),
                    source_cameras=(b["K"], b["cam_from_world"]), heads={"rgb"})
        loss = losses.photometric(out["rgb"].flatten(0, 1), b["target_images"].flatten(0, 1), 1.0, 5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        curve.append(float(loss.detach()))
    print(f"trained {STEPS} steps; photometric loss {curve[0]:.3f} -> {curve[-1]:.3f}" if curve else "untrained")
model.eval()

# %% [markdown]
# ## Generated view, teacher render, and the regions

# %%
h, w = batch["images"].shape[-2:]
with torch.no_grad():
    out = model(batch["images"], target_cameras=(batch["target_K"], batch["target_cam_from_world"]),
                source_cameras=(batch["K"], batch["cam_from_world"]))
    ref = ReprojectionTeacher("oracle")(batch, out)
gen = out["rgb"][0, 0].permute(1, 2, 0)                 # [H, W, 3]
gt = batch["target_images"][0, 0].permute(1, 2, 0)      # [H, W, 3]
teacher = ref["rgb"][0, 0].permute(1, 2, 0)             # [H, W, 3]
valid = ref["valid"][0, 0]                              # [H, W]
teacher_hit = ref["depth"][0, 0] > 0
target_hit = batch["target_depth"][0, 0] > 0
regions = {"visible": valid, "edge": teacher_hit & ~valid, "disoccluded": target_hit & ~teacher_hit,
           "background": ~target_hit & ~teacher_hit}
err_gt = (gen - gt).abs().mean(-1)                      # [H, W] L1 against the true target view
err_teacher = torch.where(teacher_hit, (gen - teacher).abs().mean(-1), torch.full_like(err_gt, float("nan")))

label = torch.zeros(h, w, dtype=torch.long)
for k, m in enumerate(regions.values()):
    label[m] = k
fig, axes = plt.subplots(1, 6, figsize=(15, 2.9))
panels = [(batch["images"][0, 0].permute(1, 2, 0), "source 0"), (batch["images"][0, 1].permute(1, 2, 0), "source 2"),
          (gt, "target (truth)"), (teacher, "teacher render"), (gen, "generated")]
for ax, (img, title) in zip(axes, panels):
    ax.imshow(img.clamp(0, 1).numpy())
    ax.set_title(title, fontsize=9)
im = axes[5].imshow(label.numpy(), cmap=plt.get_cmap("Set2", len(regions)), vmin=-0.5, vmax=len(regions) - 0.5)
axes[5].set_title("regions", fontsize=9)
cb = fig.colorbar(im, ax=axes[5], ticks=range(len(regions)), fraction=0.046)
cb.ax.set_yticklabels(list(regions), fontsize=7)
for ax in axes:
    ax.axis("off")
fig.tight_layout()
fig.savefig(out_dir / "views.png", dpi=90)
plt.show()

# %% [markdown]
# ## Per-pixel error maps and per-region statistics

# %%
def psnr(mask):
    return float(losses.psnr(gen.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None], mask[None])) if mask.any() \
        else float("nan")


stats = []
for name, m in regions.items():
    n = int(m.sum())
    stats.append({"region": name, "fraction": n / m.numel(), "l1_truth": float(err_gt[m].mean()) if n else float("nan"),
                  "psnr_truth": psnr(m),
                  "l1_teacher": float(err_teacher[m & teacher_hit].mean()) if (m & teacher_hit).any() else float("nan")})
print(f"{'region':>12} {'pixels':>7} {'L1 truth':>9} {'PSNR truth':>11} {'L1 teacher':>11}")
for s in stats:
    print(f"{s['region']:>12} {s['fraction']:>7.1%} {s['l1_truth']:>9.4f} {s['psnr_truth']:>11.2f} {s['l1_teacher']:>11.4f}")
teacher_psnr = float(losses.psnr(teacher.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None], valid[None]))
print(f"teacher against truth on visible pixels: {teacher_psnr:.2f} dB (the oracle teacher's own error)")

fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
vmax = float(err_gt.max())
for ax, (e, title) in zip(axes[:2], [(err_gt, "|generated - truth|"), (err_teacher, "|generated - teacher|")]):
    imh = ax.imshow(e.numpy(), cmap="magma", vmin=0, vmax=vmax)
    ax.contour(regions["disoccluded"].float().numpy(), levels=[0.5], colors="cyan", linewidths=0.8)
    ax.set_title(title + " (cyan: disoccluded)", fontsize=9)
    ax.axis("off")
    fig.colorbar(imh, ax=ax, fraction=0.046)
names = [s["region"] for s in stats]
x = torch.arange(len(names)).numpy()
axes[2].bar(x - 0.2, [s["l1_truth"] for s in stats], 0.4, label="vs truth")
axes[2].bar(x + 0.2, [s["l1_teacher"] for s in stats], 0.4, label="vs teacher")
axes[2].set_xticks(x, names, fontsize=8)
axes[2].set_ylabel("mean L1 (sRGB)")
axes[2].legend(fontsize=8)
axes[2].set_title("error per region", fontsize=9)
fig.tight_layout()
fig.savefig(out_dir / "errors.png", dpi=90)
plt.show()
