#!/usr/bin/env python3
"""The 1B recipe (configs/vggt1b_nvs.yaml) on the CPU at a tiny size, randomly initialised (no official weights):

1. two optimisation steps in one process, aggregator frozen, peak memory printed;
2. the same two steps under torchrun with 2 processes (gloo), losses against step 1;
3. one loss of the config's objective in fp32, with gradient checkpointing, and under CPU bf16 autocast.

  python scripts/recipe_1b_cpu.py [--out /tmp/recipe_1b]     # about 10 GB of memory per process; minutes
Exit status 0 when the checks hold (tolerances printed); the tables go to stdout.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIG = ROOT / "configs" / "vggt1b_nvs.yaml"
SIZE = 28  # 2 x 2 patches of 14: the smallest image the 1B model takes
# what this check changes in the recipe: random init, tiny data, two steps, no disk-heavy checkpoints kept
OVERRIDES = ["model.init=", "steps=2", "batch_size=2", "checkpoint_every=1000", "log_every=1", "threads=1",
             "data.source_views=2", "data.min_source_views=0", "data.target_views=1", "optim.warmup_steps=1",
             "loss.ssim_window=3", "device=cpu",
             # the reprojection from the data's geometry, unperturbed: the same input whatever the process count
             "reprojection.geometry=data", "reprojection.augment=0", "reprojection.drop_view=0"]
BF16_TOLERANCE = 0.05  # relative: bf16 keeps 8 mantissa bits through 24 layers
DDP_TOLERANCE = 1e-4   # relative: two processes at batch 1 each against one at batch 2 (float rounding)


def write_data(root: Path) -> Path:
    """Two nerfstudio-format scenes of 4 views (images + depth) at SIZE x SIZE."""
    import torch

    from distill.data import write_scene_dataset
    from renderers import Camera

    for s in range(2):
        g = torch.Generator().manual_seed(s)
        cams = Camera.orbit(4, 3.0 + s, elevation_deg=20, start_deg=10 * s, fov_x_deg=60, width=SIZE, height=SIZE)
        images = torch.rand(4, SIZE, SIZE, 3, generator=g)
        depth = 2.0 + s + torch.rand(4, SIZE, SIZE, generator=g)
        write_scene_dataset(root / f"scene_{s}", images, cams, depth, torch.ones(4, SIZE, SIZE, dtype=torch.bool),
                            overwrite=True)
    return root


def peak_gib(who=resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 2**20


def losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def env() -> dict:
    e = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    return e


def step_losses_in_subprocess(data: Path, out: Path, nproc: int) -> tuple[list[float], float, float]:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"] \
        if nproc > 1 else [sys.executable]
    t0 = time.perf_counter()
    proc = subprocess.run([*launcher, "-m", "distill", "train", str(CONFIG), *OVERRIDES, f"data.path={data}",
                           f"out={out}", "--no-progress", "--overwrite"], env=env(), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"training with {nproc} process(es) failed:\n{proc.stderr[-3000:]}")
    return losses(out), time.perf_counter() - t0, peak_gib(resource.RUSAGE_CHILDREN)


def objective_losses(data: Path) -> dict:
    """The config's objective on one batch: fp32, fp32 with gradient checkpointing, CPU bf16 autocast."""
    import contextlib

    import torch

    from distill.config import load_config
    from distill.data import collate, load_scenes, make_sample
    from distill.train import build_model, make_objective

    torch.set_num_threads(1)
    cfg = load_config(CONFIG, OVERRIDES + [f"data.path={data}", "out=/tmp/unused"])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    scene = load_scenes(data, 14)[0]
    batch = collate([make_sample(scene, [0, 1, 2], 2)], torch.device("cpu"))
    objective = make_objective(cfg)
    results = {}
    for name, checkpointing, amp in (("fp32", False, contextlib.nullcontext),
                                     ("fp32 + checkpointing", True, contextlib.nullcontext),
                                     ("bf16 autocast", False, lambda: torch.autocast("cpu", dtype=torch.bfloat16))):
        model.aggregator.gradient_checkpointing = checkpointing
        model.aggregator.patch_embed.gradient_checkpointing = checkpointing
        torch.manual_seed(1)  # the objective's own draws (reprojection perturbation) alike in every variant
        t0 = time.perf_counter()
        loss, _ = objective(model, batch, amp)
        loss.backward()
        grads = sum(float(p.grad.float().norm() ** 2) for p in model.parameters() if p.grad is not None) ** 0.5
        model.zero_grad(set_to_none=True)
        results[name] = (float(loss.detach()), grads, time.perf_counter() - t0)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="/tmp/recipe_1b", help="scratch folder (data and two runs)")
    args = parser.parse_args()
    out = Path(args.out)
    data = write_data(out / "data")
    ok = True

    one, t1, m1 = step_losses_in_subprocess(data, out / "one", 1)
    print(f"1 process : losses {one}  {t1:.0f} s  peak {m1:.1f} GiB (whole process: 1.26B fp32 weights included)")
    two, t2, m2 = step_losses_in_subprocess(data, out / "two", 2)
    print(f"2 processes (torchrun, gloo): losses {two}  {t2:.0f} s  peak {m2:.1f} GiB per process")
    rel = max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(one, two))
    ok &= len(one) == len(two) == 2 and rel <= DDP_TOLERANCE
    print(f"  DDP against one process: max relative loss difference {rel:.2e} (tolerance {DDP_TOLERANCE:g})")

    results = objective_losses(data)
    ref_loss, ref_grad, _ = results["fp32"]
    print(f"{'objective':<22} {'loss':>10} {'grad norm':>10} {'seconds':>8} {'rel. loss diff':>14}")
    for name, (loss, grad, seconds) in results.items():
        d = abs(loss - ref_loss) / max(abs(ref_loss), 1e-12)
        print(f"{name:<22} {loss:>10.6f} {grad:>10.4f} {seconds:>8.1f} {d:>14.2e}")
    ok &= results["fp32 + checkpointing"][0] == ref_loss
    ok &= abs(results["bf16 autocast"][0] - ref_loss) <= BF16_TOLERANCE * abs(ref_loss)
    print(f"checkpointing: the same loss bit for bit; bf16: within {BF16_TOLERANCE:.0%} of fp32 -> "
          + ("ok" if ok else "FAILED"))
    print(f"peak of this process (objective check): {peak_gib():.1f} GiB")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
