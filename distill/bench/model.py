"""Forward time, peak memory and tokens per second of model.VGGT against the number of frames.

Each row runs in a fresh subprocess so that its peak memory is its own (CPU: growth of ru_maxrss over the
model's own footprint; CUDA: torch.cuda.max_memory_allocated over the weights). Weights are random unless
--weights names a checkpoint; the numbers do not depend on them. Examples:
  distill bench model                                        # tiny on the CPU, 1..32 frames at 112x112
  distill bench model --config small --frames 1 4 16
  distill bench model --config vggt-1b --device cuda --size 350 518 --frames 1 8 32 100 200
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

CPU_FRAMES = [1, 2, 4, 8, 16, 32]
GPU_FRAMES_1B = [1, 2, 4, 8, 16, 32, 64, 100, 200]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", help="a name in model.CONFIGS (tiny, tiny-dino, small, vggt-1b)")
    p.add_argument("--frames", type=int, nargs="+", default=None,
                   help=f"frame counts (default {CPU_FRAMES}; {GPU_FRAMES_1B} for vggt-1b on CUDA)")
    p.add_argument("--size", type=int, nargs="+", default=None, metavar="PX",
                   help="image size: one value (square) or HEIGHT WIDTH, multiples of the patch size "
                        "(default 112 for small configs, 350 518 for vggt-1b)")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (cuda when available)")
    p.add_argument("--repeats", type=int, default=3, help="timed forwards per row (best and median shown)")
    p.add_argument("--queries", type=int, default=0, help="query points to track (0: no track head)")
    p.add_argument("--weights", default=None, help="a checkpoint for VGGT.from_pretrained (default: random)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)


def _resolve(args: argparse.Namespace) -> dict:
    import torch

    from model import get_config

    config = get_config(args.config)
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; use --device cpu")
    big = config.embed_dim >= 1024
    size = args.size or ([350, 518] if big else [112])
    if len(size) == 1:
        size = size * 2
    if len(size) != 2 or any(s <= 0 or s % config.patch_size for s in size):
        raise ValueError(f"--size {args.size}: give one or two positive multiples of {config.patch_size}")
    frames = args.frames or (GPU_FRAMES_1B if big and device.startswith("cuda") else CPU_FRAMES)
    if any(f < 1 for f in frames):
        raise ValueError(f"--frames {frames}: frame counts must be >= 1")
    if args.repeats < 1:
        raise ValueError("--repeats must be >= 1")
    return dict(config=args.config, device=device, frames=frames, height=size[0], width=size[1], repeats=args.repeats,
                queries=args.queries, weights=args.weights, threads=args.threads)


def _measure(spec: dict, frames: int) -> dict:
    """One row, in this process: build the model, run forwards of `frames` frames, report time and memory."""
    import resource

    import torch

    from model import VGGT

    if spec["threads"]:
        torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    cuda = device.type == "cuda"
    if spec["weights"]:
        model = VGGT.from_pretrained(spec["weights"], config=spec["config"], device=device)
    else:
        torch.manual_seed(0)
        with device:
            model = VGGT.from_config(spec["config"])
    model.eval()
    g = torch.Generator(device=device).manual_seed(0)
    h, w = spec["height"], spec["width"]
    images = torch.rand(frames, 3, h, w, generator=g, device=device)
    queries = None
    if spec["queries"]:
        queries = torch.rand(spec["queries"], 2, generator=g, device=device) * torch.tensor([w, h], device=device)

    def forward():
        model.infer(images, queries)
        if cuda:
            torch.cuda.synchronize()

    if cuda:
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
    else:
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    forward()  # the first forward sets the peak (and warms up kernels)
    first = time.perf_counter() - t0
    peak = (torch.cuda.max_memory_allocated() if cuda
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024) - base
    times = []
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        forward()
        times.append(time.perf_counter() - t0)
    patches = (h // model.config.patch_size) * (w // model.config.patch_size)
    tokens = frames * (patches + model.aggregator.patch_start_idx)
    return dict(frames=frames, seconds=min(times), median=statistics.median(times), first=first, peak=max(peak, 0), tokens=tokens,
                device=torch.cuda.get_device_name(device) if cuda else "cpu", params=sum(
                    p.numel() for p in model.parameters()))


def _row_in_subprocess(spec: dict, frames: int) -> dict:
    payload = json.dumps(dict(spec, frames=frames))
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "distill.bench.model", "--worker", payload],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        reason = tail[-1] if tail else f"exit status {proc.returncode}"
        if proc.returncode < 0 or "out of memory" in reason.lower():
            return dict(frames=frames, error=f"failed: {reason[:80]}")
        raise RuntimeError(f"bench worker for {frames} frames failed: {reason}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> int:
    if args.worker:
        spec = json.loads(args.worker)
        print(json.dumps(_measure(spec, spec.pop("frames"))))
        return 0
    spec = _resolve(args)
    frame_counts = spec.pop("frames")
    print(f"model bench: config {spec['config']}, {spec['height']}x{spec['width']}, device {spec['device']}, "
          f"queries {spec['queries']}, weights {spec['weights'] or 'random'}, best and median of {spec['repeats']}")
    header = (f"{'frames':>6} {'tokens':>9} {'best s':>8} {'median s':>9} {'first s':>8} {'peak MiB':>9} "
              f"{'tokens/s':>10}")
    print(header)
    for frames in frame_counts:
        row = _row_in_subprocess(spec, frames)
        if "error" in row:
            print(f"{frames:>6} {row['error']}", flush=True)
            break
        print(f"{frames:>6} {row['tokens']:>9} {row['seconds']:>8.3f} {row['median']:>9.3f} {row['first']:>8.3f} "
              f"{row['peak'] / 2**20:>9.1f} {row['tokens'] / row['seconds']:>10.0f}", flush=True)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="distill bench model", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
