"""Accuracy for time: the model's training-free speed-ups, each as a row of one table.

`distill bench speedup` (the default): every option of --options (exact; token merging in the global attention,
mergeR / mergeRp; frameK = global_frame_layers K) at every frame count of --frames (8, 32, 64, 128), each row in
a fresh process: forward time, peak memory, and with the shipped tiny weights on the held-out scenes of --data its
error against the exact model (depth AbsRel, point Chamfer / extent, head camera AUC@30, and AUC@30 of the cameras
distill.camera_solver solves from the match head's correspondences); then time and memory of the 1B architecture
with random weights (--big-frames of --big-size²). --plot draws time against accuracy, --md writes the page.
  distill bench speedup --md docs/speedup.md --plot docs/speedup.png

With --layers, the older sweep of global_frame_layers alone: for each setting k (the first k global blocks attend within frames; k = 0 is the exact model) it prints forward
time, peak memory over the loaded model (CUDA: every row; CPU: the first row only, as the resident set keeps
what it freed; attention through SDPA stores no N x N matrix either way, so k changes time, not memory), and
the outputs' agreement with the exact model's on the same inputs:
camera AUC@5 / AUC@30 of the relative poses (distill.geometry_eval's protocol, the exact cameras as truth),
depth AbsRel (frame-median scaling) and point Chamfer relative to the scene's extent (after a similarity
alignment). Inputs: procedural scenes rendered by GL (`--config tiny`: the shipped tiny weights), or random
images (`--config vggt-1b` or any other name: deterministic random weights, the architecture against itself).
Examples:
  distill bench speedup                                            # shipped tiny weights, 2 scenes x 16 views
  distill bench speedup --config vggt-1b --frames 8 --size 112 --layers 0 4 8 12 16 24
  distill bench speedup --config vggt-1b --device cuda --frames 200 --size 518 --csv out/speedup.csv
"""
from __future__ import annotations

import argparse
import csv
import os
import time

from distill.errors import DistillError

COLUMNS = ("config", "inputs", "frames", "size", "layers", "seconds", "speedup", "peak_mib", "auc5", "auc30",
           "absrel", "chamfer_rel")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny",
                   help="tiny: the shipped tiny weights on procedural scenes; another model.CONFIGS name: "
                        "deterministic random weights on random images")
    p.add_argument("--layers", type=int, nargs="+", default=None,
                   help="global_frame_layers settings (default: 0 .. depth in about five steps)")
    p.add_argument("--frames", type=int, nargs="+", default=None,
                   help=f"frame counts of the table (default {' '.join(map(str, TABLE_FRAMES))}); with --layers, "
                        "frames per scene (default 16)")
    p.add_argument("--size", type=int, default=None, help="image side in pixels (default 112, 126 for tiny)")
    p.add_argument("--scenes", type=int, default=2, help="scenes (tiny) or random image sets (others)")
    p.add_argument("--repeats", type=int, default=2, help="timed forwards per row after a first one that sets the peak (best kept; 0: the first, timed)")
    p.add_argument("--weights", default=None, help="a VGGT checkpoint (e.g. the official model.pt) instead of "
                                                    "random weights; --config then names its architecture")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--seed", type=int, default=0, help="scene / image seed")
    p.add_argument("--csv", default=None, help="also write the table to this CSV file (atomically)")
    p.add_argument("--options", nargs="+", default=None, metavar="NAME",
                   help=f"the table's options (default {' '.join(DEFAULT_OPTIONS)}): exact, mergeR (token merging of "
                        "the share R of mergeable tokens), mergeRp (with proportional attention), frameK "
                        "(global_frame_layers K)")
    p.add_argument("--data", nargs="+", default=list(DEFAULT_DATA), metavar="DIR",
                   help="folders of held-out scenes (transforms.json each) for the tiny rows; N frames are their "
                        "scenes' views, one scene after another")
    p.add_argument("--solve-scenes", type=int, default=1,
                   help="scenes of each input whose cameras the solver solves (the first ones; 0: no solver column)")
    p.add_argument("--big-config", default="vggt-1b", help="the architecture of the time and memory rows")
    p.add_argument("--big-frames", type=int, nargs="+", default=list(BIG_FRAMES), help="its frame counts")
    p.add_argument("--big-size", type=int, default=112, help="its image side")
    p.add_argument("--big-options", nargs="+", default=None, help="its options (default: --options)")
    p.add_argument("--no-big", action="store_true", help="no rows for the big architecture")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads of each row (default: torch's)")
    p.add_argument("--plot", default=None, help="write the time-against-accuracy figure (PNG) here")
    p.add_argument("--md", default=None, help="write the markdown page (command, date, machine, table) here")
    p.add_argument("--machine", default=None, help="the machine as the page names it (default: from this one)")


def _inputs(config: str, scenes: int, frames: int, size: int, seed: int) -> list:
    """[S, 3, H, W] image sets: GL renders of procedural scenes on an orbit (tiny), else seeded random images."""
    import torch

    if config != "tiny":
        g = torch.Generator().manual_seed(seed)
        return [torch.rand(frames, 3, size, size, generator=g) for _ in range(scenes)]
    from renderers import GLRenderer

    from ..data.scenes import make_scene
    renderer = GLRenderer()
    out = []
    for i in range(scenes):
        ps = make_scene(seed + i, unlit=True)
        rgb = renderer.render(ps.scene, ps.orbit(frames, size, size)).rgb  # [S, H, W, 3]
        out.append(rgb.permute(0, 3, 1, 2).contiguous().clamp(0, 1))
    return out


def _model(config: str, device, weights: str | None = None):
    from model import VGGT
    from model.nvs import VGGTNVS

    from ..weights import shipped_weights
    from .model import deterministic_weights

    if weights:
        return VGGT.from_pretrained(weights, config=config, device=device).eval()
    if config == "tiny":
        shipped = shipped_weights()
        if shipped is None:
            raise DistillError("--config tiny: the shipped tiny weights are missing (distill/assets/weights); "
                               "reinstall the package or use --config vggt-1b")
        return VGGTNVS.from_pretrained(shipped[0]).to(device).eval()
    with device:
        model = VGGT.from_config(config, enable_track=False)
    deterministic_weights(model)
    return model.eval()


def _forward(model, images):
    """(cameras [S, 3, 4], depth [S, H, W], points [S, H, W, 3]) of one image set, float64 on the CPU."""
    import torch

    from model import decode_pose
    from model.nvs import VGGTNVS

    with torch.inference_mode():
        x = images[None]
        out = model(x, heads={"camera", "depth", "point"}) if isinstance(model, VGGTNVS) else model(x)
        E, _ = decode_pose(out["pose_enc"][0].float(), tuple(images.shape[-2:]))
        return tuple(t.detach().to("cpu", torch.float64) for t in (E, out["depth"][0, ..., 0],
                                                                       out["world_points"][0]))


def _agreement(pred: tuple, exact: tuple, seed: int) -> dict:
    from ..geometry_eval import depth_metrics, point_metrics, pose_metrics, relative_pose_errors

    rot, trans = relative_pose_errors(pred[0], exact[0])
    cams = pose_metrics(rot, trans, thresholds=(5, 30))
    depth = depth_metrics(pred[1], exact[1])
    points = point_metrics(pred[2].reshape(-1, 3), exact[2].reshape(-1, 3), max_points=5000, seed=seed)
    return dict(auc5=cams["auc5"], auc30=cams["auc30"], absrel=depth["absrel_frame"], chamfer_rel=points["chamfer_rel"])


def sweep(config: str, layers: list[int], frames: int, size: int, scenes: int, repeats: int, device: str,
          seed: int, weights: str | None = None) -> list[dict]:
    """One row per setting in `layers`: best forward time summed over the scenes, peak memory, mean agreement."""
    import torch

    from .model import _rss, memory_base

    dev = torch.device(device)
    model = _model(config, dev, weights)
    sets = [x.to(dev) for x in _inputs(config, scenes, frames, size, seed)]
    agg = model.aggregator
    _forward(model, sets[0])  # warm-up: the first forward's one-off costs belong to no setting
    exact = None
    rows = []
    for k in layers:
        agg.global_frame_layers = k
        seconds, outs = 0.0, []
        base = memory_base(dev.type == "cuda")
        for x in sets:
            best = float("inf")
            for _ in range(max(repeats, 1)):
                t0 = time.perf_counter()
                result = _forward(model, x)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                best = min(best, time.perf_counter() - t0)
            seconds += best
            outs.append(result)
        peak = (torch.cuda.max_memory_allocated() if dev.type == "cuda" else _rss()[1]) - base
        if exact is None:
            exact = outs  # layers[0] is 0: the reference
        scores = [_agreement(o, e, seed + i) for i, (o, e) in enumerate(zip(outs, exact))]
        # the CPU's resident set keeps what the first setting freed, so only the first row's growth is its own
        own_peak = dev.type == "cuda" or not rows
        row = dict(config=config, inputs="procedural" if config == "tiny" else "random", frames=frames, size=size,
                   layers=k, seconds=seconds, peak_mib=max(peak, 0) / 2**20 if own_peak else None)
        row |= {key: sum(s[key] for s in scores) / len(scores) for key in scores[0]}
        rows.append(row)
    for row in rows:
        row["speedup"] = rows[0]["seconds"] / row["seconds"]
    agg.global_frame_layers = 0
    return rows


def _write_csv(path: str, rows: list[dict]) -> None:
    """The table as CSV at `path`, atomically (distill.fsio: a temporary file renamed into place, the umask's
    mode, nothing left behind on failure)."""
    import io

    from ..fsio import atomic_text

    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows({k: r[k] for k in COLUMNS} for r in rows)
    atomic_text(path, buf.getvalue())


def check(config: str, layers: list[int] | None, frames: int, size: int | None, scenes: int,
          flag: str = "--") -> tuple[list[int], int]:
    """(settings with the exact model, 0, first; image size) of a sweep, or a DistillError naming the option
    (`flag` + its name: `--layers`, or `--speedup-layers` from `distill bench tradeoff`)."""
    from model import get_config

    try:
        cfg = get_config(config)
    except ValueError as exc:
        raise DistillError(f"{flag}config {config!r}: {exc}") from None
    depth = cfg.depth
    if layers is None:
        layers = sorted({0, *range(max(depth // 4, 1), depth + 1, max(depth // 4, 1))})
    if any(not isinstance(k, int) or not 0 <= k <= depth for k in layers):
        raise DistillError(f"{flag}layers {list(layers)}: each setting must lie in 0..{depth} (the config's depth)")
    layers = [0] + [k for k in dict.fromkeys(layers) if k != 0]  # the exact model first: the reference
    size = size or (126 if config == "tiny" else 112)
    if size <= 0 or size % cfg.patch_size:
        raise DistillError(f"{flag}size {size}: use a positive multiple of the patch size {cfg.patch_size}")
    if frames < 2 or scenes < 1:
        raise DistillError(f"{flag}frames must be >= 2 (camera pairs) and {flag}scenes >= 1 (got {frames}, {scenes})")
    return layers, size


def run(args: argparse.Namespace) -> int:
    from distill.devices import resolve_device

    resolve_device(args.device)  # a one-line refusal of a device that is not here, before any work
    if args.layers is None:
        if args.machine is None:
            import platform
            args.machine = f"{os.cpu_count()}-core CPU ({platform.machine()}), torch {_torch_version()}" + \
                (", no GPU" if args.device == "cpu" else f", {args.device}")
        return run_table(args)
    if args.frames is not None and len(args.frames) != 1:
        raise DistillError(f"--frames {args.frames}: with --layers, one frame count per scene")
    args.frames = args.frames[0] if args.frames else 16
    layers, size = check(args.config, args.layers, args.frames, args.size, args.scenes)
    rows = sweep(args.config, layers, args.frames, size, args.scenes, args.repeats, args.device, args.seed,
                 args.weights)
    print(f"speedup bench: config {args.config} ({rows[0]['inputs']} inputs), {args.scenes} x {args.frames} frames "
          f"of {size}x{size}, {args.device}; agreement with the exact model (layers 0); time summed over scenes")
    print(f"{'layers':>6} {'seconds':>8} {'speedup':>7} {'peak MiB':>9} {'AUC@5':>6} {'AUC@30':>6} {'AbsRel':>7} "
          f"{'Chamfer/ext':>11}")
    for r in rows:
        peak = "-" if r["peak_mib"] is None else f"{r['peak_mib']:.1f}"
        print(f"{r['layers']:>6} {r['seconds']:>8.3f} {r['speedup']:>7.2f} {peak:>9} {r['auc5']:>6.1f} "
              f"{r['auc30']:>6.1f} {r['absrel']:>7.4f} {r['chamfer_rel']:>11.4f}")
    if args.csv:
        _write_csv(args.csv, rows)
        print(f"wrote {args.csv}")
    return 0


def _torch_version() -> str:
    import torch
    return torch.__version__


# ----------------------------------------------------------------------------- the options table

DEFAULT_OPTIONS = ("exact", "merge0.5", "merge0.9", "merge0.9p", "frame1", "frame2")
TABLE_FRAMES = (8, 32, 64, 128)
BIG_FRAMES = (8, 16, 32)
DEFAULT_DATA = ("data/eval_noise_arc30", "data/eval_varied")
TABLE_COLUMNS = ("model", "option", "frames", "size", "seconds", "speedup", "peak_mib", "absrel", "chamfer_rel",
                 "auc30", "solved_auc30", "solved_true_auc30", "solve_seconds")


def parse_option(name: str, depth: int) -> dict:
    """An option's aggregator settings: "exact"; "mergeR" (token merging of the share R in (0, 1] of the
    mergeable tokens in every global block), "mergeRp" (the same with proportional attention); "frameK"
    (global_frame_layers K: the first K global blocks attend within frames). Raises DistillError."""
    import re

    m = re.fullmatch(r"exact|merge(\d*\.?\d+)(p?)|frame(\d+)", name)
    if m is None:
        raise DistillError(f"--options {name!r}: use exact, mergeR (e.g. merge0.9), mergeRp (proportional "
                           "attention) or frameK (e.g. frame2)")
    if name == "exact":
        return dict(merge_ratio=0.0, merge_proportional=False, global_frame_layers=0)
    if m.group(1) is not None:
        ratio = float(m.group(1))
        if not 0.0 < ratio <= 1.0:
            raise DistillError(f"--options {name!r}: the merge ratio must lie in (0, 1]")
        return dict(merge_ratio=ratio, merge_proportional=m.group(2) == "p", global_frame_layers=0)
    k = int(m.group(3))
    if not 1 <= k <= depth:
        raise DistillError(f"--options {name!r}: frameK needs K in 1..{depth} (the config's depth)")
    return dict(merge_ratio=0.0, merge_proportional=False, global_frame_layers=k)


def apply_option(aggregator, settings: dict) -> None:
    for key, value in settings.items():
        setattr(aggregator, key, value)


def scene_frames(data: list[str], frames: int, cameras: bool = False) -> tuple:
    """(images [frames, 3, H, W], scene of each frame[, true cam_from_world [frames, 3, 4] with `cameras`]): the scenes of the `data` folders in order (all views of
    one scene, then the next), read until `frames` frames, each resized (bilinear, antialiased) to the first
    scene's size when it differs (the errors compare options on the same inputs, so the aspect change is shared);
    DistillError when they hold fewer frames."""
    from pathlib import Path

    import torch
    import torch.nn.functional as F

    from ..data import load_dataset

    images, scene, truth = [], [], []
    folders = [d for root in data for d in sorted(Path(root).iterdir()) if (d / "transforms.json").is_file()]
    for i, folder in enumerate(folders):
        if len(scene) >= frames:
            break
        ds = load_dataset(folder)
        take = min(len(ds), frames - len(scene))
        x = ds.images[:take].permute(0, 3, 1, 2).float()
        if images and x.shape[-2:] != images[0].shape[-2:]:
            x = F.interpolate(x, size=tuple(images[0].shape[-2:]), mode="bilinear", antialias=True,
                              align_corners=False).clamp(0, 1)
        images.append(x)
        truth.append(ds.cameras.cam_from_world[:take].float())
        scene += [i] * take
    if len(scene) < frames:
        raise DistillError(f"--data {' '.join(data)}: {len(scene)} frames in its scenes, fewer than --frames {frames}")
    out = torch.cat(images).contiguous().float(), torch.tensor(scene)
    return (*out, torch.cat(truth)) if cameras else out


def _table_worker(spec: dict) -> dict:
    """One (option, frames) row in this process: time and peak memory of the forward; with `save`, the outputs
    (and the solved cameras per scene) written there for the parent to compare."""
    import gc

    import torch

    from model import decode_pose

    from .model import _rss, memory_base

    torch.set_num_threads(spec["threads"]) if spec.get("threads") else None
    dev = torch.device(spec["device"])
    tiny = spec["model"] == "tiny"
    model = _model("tiny" if tiny else spec["model"], dev)
    settings = parse_option(spec["option"], model.config.depth)
    apply_option(model.aggregator, settings)
    true_E = None
    if tiny:
        images, scene, true_E = scene_frames(spec["data"], spec["frames"], cameras=True)
    else:
        g = torch.Generator().manual_seed(spec["seed"])
        images = torch.rand(spec["frames"], 3, spec["size"], spec["size"], generator=g)
        scene = torch.zeros(spec["frames"], dtype=torch.long)
    images = images.to(dev)
    gc.collect()
    base = memory_base(dev.type == "cuda")
    times = []
    for i in range(spec["repeats"] + 1):  # the first forward sets the peak; it is timed only without repeats
        t0 = time.perf_counter()
        result = _forward(model, images)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i == 0:
            peak = (torch.cuda.max_memory_allocated() if dev.type == "cuda" else _rss()[1]) - base
        if i > 0 or spec["repeats"] == 0:
            times.append(time.perf_counter() - t0)
    row = dict(seconds=min(times), peak_mib=max(peak, 0) / 2**20, solve_seconds=float("nan"))
    if spec.get("save"):
        saved = dict(zip(("E", "depth", "points"), result), scene=scene, true_E=true_E)
        if tiny and spec.get("solve"):
            saved["solved"], row["solve_seconds"] = _solve_scenes(model, images, scene, result, decode_pose,
                                                                   spec["solve_scenes"])
        torch.save(saved, spec["save"])
    return row


def _solve_scenes(model, images, scene, result, decode_pose, solve_scenes: int):
    """The camera solver (distill.camera_solver.solve_cameras: the shipped match head's correspondences, PnP and
    bundle adjustment) on the first `solve_scenes` scenes of the input, from descriptors of the whole input under
    the option: per scene the solved cam_from_world [v, 3, 4]; and the seconds it took."""
    import torch

    from ..camera_solver import solve_cameras
    from ..correspondence import aggregator_layers, find_matcher
    from ..weights import shipped_weights

    matcher = find_matcher(model, shipped_weights()[0])
    if matcher is None:
        raise DistillError("the shipped tiny weights have no match head: run with --solve-scenes 0")
    t0 = time.perf_counter()
    with torch.no_grad():
        x = images[None]
        desc = matcher(aggregator_layers(model, x), x, model.aggregator.patch_start_idx)[0].cpu()
    with torch.inference_mode():
        out = model(x, heads={"camera"})
    _, K = decode_pose(out["pose_enc"][0].float(), tuple(images.shape[-2:]))
    E, depth = result[0].float(), result[1].float()
    temperature = float(matcher.temperature.detach())
    solved = []
    for s in scene.unique().tolist()[:solve_scenes]:
        v = (scene == s).nonzero().squeeze(1)
        sol = solve_cameras(desc[v], depth[v], K[v].cpu(), E[v], temperature)
        solved.append(sol.cam_from_world.double())
    return solved, time.perf_counter() - t0


def _table_row_in_subprocess(spec: dict) -> dict:
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "distill.bench.speedup", json.dumps(spec)], capture_output=True,
                          text=True, env=env)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        raise RuntimeError(f"speedup worker ({spec['model']} {spec['option']} {spec['frames']} frames) failed: "
                           f"{tail[-1] if tail else proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _scene_agreement(pred: dict, exact: dict, seed: int) -> dict:
    """Depth AbsRel, Chamfer / extent and camera AUC@30 (head and solved) against the exact model, per scene of the
    input, averaged over its scenes (cameras are compared within a scene: across scenes no pose is defined)."""
    from ..geometry_eval import depth_metrics, point_metrics, pose_metrics, relative_pose_errors

    scores = []
    for i, s in enumerate(exact["scene"].unique().tolist()):
        v = (exact["scene"] == s).nonzero().squeeze(1)
        rot, trans = relative_pose_errors(pred["E"][v], exact["E"][v])
        row = dict(auc30=pose_metrics(rot, trans, thresholds=(30,))["auc30"],
                   absrel=depth_metrics(pred["depth"][v], exact["depth"][v])["absrel_frame"],
                   chamfer_rel=point_metrics(pred["points"][v].reshape(-1, 3), exact["points"][v].reshape(-1, 3),
                                             max_points=5000, seed=seed + i)["chamfer_rel"])
        if i < len(exact.get("solved", [])) and len(v) > 1:
            rot, trans = relative_pose_errors(pred["solved"][i], exact["solved"][i])
            row["solved_auc30"] = pose_metrics(rot, trans, thresholds=(30,))["auc30"]
            if pred.get("true_E") is not None:  # the solved cameras against the dataset's: what a user gets
                rot, trans = relative_pose_errors(pred["solved"][i], pred["true_E"][v].double())
                row["solved_true_auc30"] = pose_metrics(rot, trans, thresholds=(30,))["auc30"]
        scores.append(row)
    keys = dict.fromkeys(k for r in scores for k in r)
    return {k: sum(r[k] for r in scores if k in r) / sum(k in r for r in scores) for k in keys}


def table(options: list[str], frames: list[int], data: list[str], *, solve: int = 1, repeats: int = 1,
          big: str | None = "vggt-1b", big_frames: list[int] = BIG_FRAMES, big_size: int = 112,
          big_options: list[str] | None = None, device: str = "cpu", threads: int | None = None, seed: int = 0,
          progress=print) -> list[dict]:
    """Every option at every frame count, each row in a fresh subprocess (its own peak memory): the shipped tiny
    weights on the scenes of `data` (errors against the "exact" row of the same frames), then the `big`
    architecture with deterministic random weights on seeded random images of big_size² (time and memory only)."""
    import os
    import tempfile

    import torch

    rows = []
    base = dict(device=device, threads=threads, seed=seed, repeats=repeats, data=list(data), solve=solve > 0,
                solve_scenes=solve)
    with tempfile.TemporaryDirectory(prefix="bench_speedup_") as tmp:
        for n in frames:
            size = None
            exact = None
            for opt in ["exact"] + [o for o in options if o != "exact"]:
                path = os.path.join(tmp, f"{opt}_{n}.pt")
                r = _table_row_in_subprocess(dict(base, model="tiny", option=opt, frames=n, save=path))
                out = torch.load(path)
                exact = exact or out
                size = "x".join(map(str, out["depth"].shape[1:][::-1]))
                r |= _scene_agreement(out, exact, seed)
                rows.append(dict(model="tiny", option=opt, frames=n, size=size, **r))
                progress(_format(rows[-1], rows))
        for n in (big_frames if big else []):
            for opt in ["exact"] + [o for o in (big_options or options) if o != "exact"]:
                r = _table_row_in_subprocess(dict(base, model=big, option=opt, frames=n, size=big_size,
                                                  repeats=0, solve=False))
                rows.append(dict(model=big, option=opt, frames=n, size=f"{big_size}x{big_size}", **r))
                progress(_format(rows[-1], rows))
    return rows


def _speedup(row: dict, rows: list[dict]) -> float:
    ref = next(r for r in rows if r["model"] == row["model"] and r["frames"] == row["frames"]
               and r["option"] == "exact")
    return ref["seconds"] / row["seconds"]


def _fmt(value, spec: str) -> str:
    return "-" if value is None or value != value else format(value, spec)


TABLE_HEADER = (f"{'model':>8} {'option':>10} {'frames':>6} {'size':>8} {'seconds':>8} {'speedup':>7} "
                f"{'peak MiB':>9} {'AbsRel':>8} {'Chamfer':>8} {'AUC@30':>6} {'solved':>6} {'truth':>6} {'solve s':>7}")


def _format(r: dict, rows: list[dict]) -> str:
    r["speedup"] = _speedup(r, rows)
    return (f"{r['model']:>8} {r['option']:>10} {r['frames']:>6} {r['size']:>8} {r['seconds']:>8.3f} "
            f"{r['speedup']:>7.2f} {r['peak_mib']:>9.1f} {_fmt(r.get('absrel'), '8.4f')} "
            f"{_fmt(r.get('chamfer_rel'), '8.4f')} {_fmt(r.get('auc30'), '6.1f')} {_fmt(r.get('solved_auc30'), '6.1f')} "
            f"{_fmt(r.get('solved_true_auc30'), '6.1f')} {_fmt(r.get('solve_seconds'), '7.1f')}")


def plot_table(rows: list[dict]):
    """Time against accuracy, one curve per option (its points: the frame counts), for depth AbsRel, head camera
    AUC@30, solved camera AUC@30 against the exact model's and against the truth (tiny rows); a last panel:
    seconds against frames of the big model."""
    import matplotlib
    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tiny = [r for r in rows if r["model"] == "tiny"]
    big = [r for r in rows if r["model"] != "tiny"]
    fig, axes = plt.subplots(1, 5 if big else 4, figsize=(22 if big else 18, 4.2))
    options = list(dict.fromkeys(r["option"] for r in rows))
    for ax, key, label in zip(axes, ("absrel", "auc30", "solved_auc30", "solved_true_auc30"),
                              ("depth AbsRel vs exact (lower is better)", "head camera AUC@30 vs exact",
                               "solved camera AUC@30 vs exact", "solved camera AUC@30 vs truth")):
        for opt in options:
            pts = [(r["seconds"], r.get(key, float("nan")), r["frames"]) for r in tiny if r["option"] == opt]
            if not pts:
                continue
            line, = ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=opt)
            for s, v, n in pts:
                ax.annotate(str(n), (s, v), fontsize=7, xytext=(3, 3), textcoords="offset points",
                            color=line.get_color())
        ax.set_xscale("log")
        ax.set_xlabel("forward seconds (tiny, 2-core CPU; labels: frames)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if big:
        ax = axes[4]
        for opt in options:
            pts = [(r["frames"], r["seconds"]) for r in big if r["option"] == opt]
            if pts:
                ax.plot(*zip(*pts), "o-", label=opt)
        ax.set_xlabel(f"frames ({big[0]['model']}, random weights, {big[0]['size']})")
        ax.set_ylabel("forward seconds")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def markdown(rows: list[dict], command: str, machine: str, plot: str | None = None) -> str:
    """docs/speedup.md: the command, date, machine and the table."""
    import datetime

    lines = ["# What the model's speed-ups cost", "",
             f"Command: `{command}`  ", f"Date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC  ",
             f"Machine: {machine}", "",
             "Options: `exact` is the model as trained; `mergeR` merges the share R of the mergeable tokens in every "
             "global block (model.layers.TokenMerge, FastVGGT's partition), `mergeRp` the same with proportional "
             "attention; `frameK` runs the first K global blocks as frame attention (`global_frame_layers`).",
             "Tiny rows: the shipped tiny weights on the held-out scenes, N frames = the scenes' 8 views each, one "
             "scene after another, in one forward; errors against the exact row of the same N, per scene and "
             "averaged (cameras compared within a scene). `solved`: AUC@30 of the solved cameras "
             "(distill.camera_solver: match-head correspondences, PnP, bundle adjustment) against the exact "
             "model's solved cameras; `solved vs truth`: the same cameras against the datasets' (the accuracy a "
             "user gets, the exact row included). Big rows: time and peak memory only (random weights). Peak: growth of the "
             "resident set over the loaded model, each row in its own process.", "",
             "| model | option | frames | size | seconds | speed-up | peak MiB | AbsRel | Chamfer/ext | AUC@30 | "
             "solved AUC@30 | solved vs truth | solve s |", "|---" * 13 + "|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['option']} | {r['frames']} | {r['size']} | {r['seconds']:.3f} | "
                     f"{r['speedup']:.2f} | {r['peak_mib']:.1f} | {_fmt(r.get('absrel'), '.4f')} | "
                     f"{_fmt(r.get('chamfer_rel'), '.4f')} | {_fmt(r.get('auc30'), '.1f')} | "
                     f"{_fmt(r.get('solved_auc30'), '.1f')} | {_fmt(r.get('solved_true_auc30'), '.1f')} | "
                     f"{_fmt(r.get('solve_seconds'), '.1f')} |")
    lines += ["", f"![time against accuracy]({plot})" if plot else "", ""]
    return "\n".join(lines)


def _save_figure(fig, path) -> None:
    from ..fsio import atomic_write

    def write(tmp):
        fig.savefig(tmp, dpi=110, format="png")
    atomic_write(path, write)


TABLE_FLAGS = (("--options", "options", None), ("--frames", "frames", None), ("--data", "data", list(DEFAULT_DATA)),
               ("--repeats", "repeats", 2), ("--solve-scenes", "solve_scenes", 1), ("--big-config", "big_config",
                                                                                    "vggt-1b"),
               ("--big-frames", "big_frames", list(BIG_FRAMES)), ("--big-size", "big_size", 112),
               ("--big-options", "big_options", None), ("--no-big", "no_big", False), ("--threads", "threads", None),
               ("--device", "device", "cpu"), ("--seed", "seed", 0), ("--csv", "csv", None), ("--plot", "plot", None),
               ("--md", "md", None))


def table_command(args) -> str:
    """The command line that makes this table (flags that differ from their defaults)."""
    import shlex

    parts = ["distill bench speedup"]
    for flag, attr, default in TABLE_FLAGS:
        value = getattr(args, attr)
        if value == default:
            continue
        if value is True:
            parts.append(flag)
        else:
            parts += [flag, *(shlex.quote(str(v)) for v in (value if isinstance(value, list) else [value]))]
    return " ".join(parts)


def run_table(args) -> int:
    from model import get_config

    depth = get_config("tiny").depth
    options = list(dict.fromkeys(args.options or DEFAULT_OPTIONS))
    for o in options + list(args.big_options or []):
        parse_option(o, depth)
    frames = args.frames or list(TABLE_FRAMES)
    if any(n < 2 for n in frames):
        raise DistillError(f"--frames {frames}: each must be >= 2 (camera pairs)")
    if args.solve_scenes < 0:
        raise DistillError(f"--solve-scenes {args.solve_scenes}: give 0 (no solver) or more")
    for root in args.data:
        if not os.path.isdir(root):
            raise DistillError(f"--data {root}: no such folder of scenes")
    big = None if args.no_big else args.big_config
    if big is not None:
        try:
            bcfg = get_config(big)
        except ValueError as exc:
            raise DistillError(f"--big-config {big!r}: {exc}") from None
        if args.big_size <= 0 or args.big_size % bcfg.patch_size:
            raise DistillError(f"--big-size {args.big_size}: use a positive multiple of {bcfg.patch_size}")
    print(f"speedup table: options {' '.join(options)}; tiny (shipped) on {' '.join(args.data)}"
          + (f"; {big} random weights at {args.big_size}x{args.big_size}, frames {args.big_frames}" if big else "")
          + f"; {args.device}")
    print(TABLE_HEADER)
    rows = table(options, frames, args.data, solve=args.solve_scenes, repeats=args.repeats, big=big,
                 big_frames=args.big_frames, big_size=args.big_size, big_options=args.big_options,
                 device=args.device, threads=args.threads, seed=args.seed, progress=lambda s: print(s, flush=True))
    command = table_command(args)
    if args.csv:
        import io

        from ..fsio import atomic_text
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=TABLE_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        atomic_text(args.csv, buf.getvalue())
        print(f"wrote {args.csv}")
    if args.plot:
        _save_figure(plot_table(rows), args.plot)
        print(f"wrote {args.plot}")
    if args.md:
        from ..fsio import atomic_text
        plot = os.path.relpath(args.plot, os.path.dirname(os.path.abspath(args.md))) if args.plot else None
        atomic_text(args.md, markdown(rows, command, args.machine, plot))
        print(f"wrote {args.md}")
    return 0


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(_table_worker(json.loads(sys.argv[1]))))
