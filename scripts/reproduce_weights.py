"""Reproduce the shipped weights (distill/assets/weights/tiny_nvs) from nothing: render the training data, train the
stages of configs/ in order (1-5, 7a-7c, 9), each from the previous stage's run output, write the float16 copy, and
train the match head on it (`distill train-match`, rounds 1-6). configs/README.md lists the stages.

  python scripts/reproduce_weights.py                 # hours of CPU (about 7 h on 2 cores); data/ and runs/ here
  python scripts/reproduce_weights.py --work DIR      # the same in DIR/data, DIR/runs, DIR/weights
  python scripts/reproduce_weights.py --smoke --work DIR   # 1 step a stage on one tiny scene a dataset (a minute)
  make weights / make weights-smoke

The result is WORK/weights/tiny_nvs (model + match head); copy it over distill/assets/weights/tiny_nvs to ship it.
A dataset or stage whose output exists is skipped, so a stopped chain continues where it stopped (a stage that was
killed halfway: `distill train CONFIG --resume`, then run this again).
"""
from __future__ import annotations

import argparse
import os
import random
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VIEWS = ["--size", "126x126", "112x168", "168x112"]
RING = ["--size", "126x126"]
# name, scenes, render-dataset arguments (besides --scenes and --out); as recorded in docs/training_history.md
DATASETS = [
    ("train", 32, ["--views", "8", *RING, "--seed", "0"]),
    ("eval_varied", 8, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "3000"]),
    ("train_varied", 96, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "2000", "--renderer", "gl"]),
    ("train_varied2", 160, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "2100", "--renderer", "gl"]),
    ("train_varied3", 640, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "2300", "--renderer", "gl"]),
    ("train_arc90", 640, ["--rig", "varied", "--azimuth-span", "90", "--views", "8", *VIEWS, "--seed", "4000",
                          "--renderer", "gl"]),
    ("train_ring2", 288, ["--views", "8", *RING, "--seed", "7000", "--renderer", "gl"]),
    ("train_m30", 300, ["--rig", "varied", "--ground-texture", "noise", "--azimuth-span", "30", "--views", "8", *VIEWS,
                        "--seed", "20000", "--renderer", "gl"]),
    ("train_m90", 300, ["--rig", "varied", "--ground-texture", "noise", "--azimuth-span", "90", "--views", "8", *VIEWS,
                        "--seed", "30000", "--renderer", "gl"]),
    ("train_mvar", 300, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "40000", "--renderer", "gl"]),
    ("val_m30", 4, ["--rig", "varied", "--ground-texture", "noise", "--azimuth-span", "30", "--views", "8", *VIEWS,
                    "--seed", "60000", "--renderer", "gl"]),
    # Mitsuba's renders (the default renderer) for the match head's round 6 (2026-12-21)
    ("train_mvar_mi", 120, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "46000"]),
    ("train_ring_mi", 48, ["--views", "8", *RING, "--seed", "47000"]),
    ("val_var_mi", 4, ["--rig", "varied", "--views", "8", *VIEWS, "--seed", "66000"]),
]
# folders of links: the union of other datasets' scenes
UNIONS = [("train_geometry2", ["train", "train_varied", "train_varied2", "train_varied3"]),
          ("train_geometry3", ["train_geometry2", "train_arc90"])]
STAGES = ["tiny_nvs_cpu.yaml", "tiny_nvs_cpu_stage2.yaml", "tiny_nvs_cpu_warp.yaml", "tiny_nvs_cpu_warp_mixed.yaml",
          "tiny_nvs_cpu_reproj.yaml", "tiny_nvs_cpu_geometry_pos.yaml", "tiny_nvs_cpu_geometry_arc.yaml",
          "tiny_nvs_cpu_geometry_arc_nvs.yaml", "tiny_nvs_cpu_nvs9.yaml"]
MATCH = ["--data", "data/train_m30", "data/train_m90", "data/train_mvar", "--out", "runs/match", "--steps", "4000",
         "--pairs", "4", "--eval-data", "data/val_m30", "--eval-scenes", "2"]
# then fine-tuned from it (`--init`), as it was run: stopped by hand at step 500 of a 4,500-step schedule, resumed to
# 1,800 steps (its schedule then over 1,800)
MATCH2 = ["--data", "data/train_m30", "data/train_m90", "data/train_mvar", "--out", "runs/match2", "--pairs", "4",
          "--lr", "0.0006", "--seed", "1", "--eval-data", "data/val_m30", "--eval-scenes", "2"]
MATCH2_RUNS = [["--init", "runs/match", "--steps", "4500", "--stop-at", "500"], ["--steps", "1800", "--resume"]]
SMOKE_MATCH2_RUNS = [["--init", "runs/match", "--steps", "3", "--stop-at", "1"], ["--steps", "2", "--resume"]]
# rounds 3 and 4, each fine-tuned from the one before with a lower rate, run whole (2026-12-20, third session)
LATER_ROUNDS = [["--out", "runs/match3", "--init", "runs/match2", "--steps", "3500", "--lr", "0.0004", "--seed", "2"],
                ["--out", "runs/match4", "--init", "runs/match3", "--steps", "3000", "--lr", "0.0003", "--seed", "3"],
                ["--out", "runs/match5", "--init", "runs/match4", "--steps", "3500", "--lr", "0.00025", "--seed", "4"]]
MATCH_LATER = ["--data", "data/train_m30", "data/train_m90", "data/train_mvar", "--pairs", "4",
               "--eval-data", "data/val_m30", "--eval-scenes", "2"]
# round 6 (2026-12-21, second session), from round 5: + Mitsuba's varied and ring renders, at most 160 scenes a set
ROUND6 = ["--data", "data/train_m30", "data/train_m90", "data/train_mvar", "data/train_mvar_mi", "data/train_ring_mi",
          "--max-scenes", "160", "--pairs", "4", "--eval-data", "data/val_var_mi", "--eval-scenes", "2",
          "--out", "runs/match6", "--init", "runs/match5", "--steps", "2500", "--lr", "0.00015", "--seed", "6"]
SMOKE_TRAIN = ["steps=1", "stop_at=0", "checkpoint_every=1", "log_every=1", "threads=1"]
SMOKE_MATCH = ["--steps", "1", "--save-every", "1", "--log-every", "1", "--eval-scenes", "1", "--queries", "32"]


def _cli(argv: list[str]) -> None:
    from distill.cli import main

    print("+ distill " + " ".join(argv), flush=True)
    t0 = time.perf_counter()
    code = main(argv)
    if code:
        raise SystemExit(f"reproduce_weights: `distill {' '.join(argv)}` failed (exit {code})")
    print(f"  ({time.perf_counter() - t0:.1f} s)", flush=True)


def _link_union(data: Path, name: str, parts: list[str]) -> None:
    out = data / name
    if out.exists():
        return
    tmp = data / f".{name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for part in parts:
        for scene in sorted((data / part).glob("scene_*")):
            (tmp / scene.name).symlink_to(os.path.relpath(scene, tmp))
    tmp.rename(out)


def _link_nvs9(data: Path) -> None:
    """data/train_nvs9: data/train's ring scenes, data/train_ring2's, and 320 varied / 90°-arc scenes of
    data/train_geometry3 drawn with random.Random(9), as stage 9 was trained (docs/training_history.md)."""
    out = data / "train_nvs9"
    if out.exists():
        return
    tmp = data / ".train_nvs9.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for part in ("train", "train_ring2"):
        for scene in sorted((data / part).glob("scene_*")):
            (tmp / scene.name).symlink_to(os.path.relpath(scene, tmp))
    root = data / "train_geometry3"
    names = [n for n in sorted(os.listdir(root)) if not n.startswith("scene_00")]  # not data/train's scenes again
    for n in random.Random(9).sample(names, min(320, len(names))):
        target = Path(os.path.realpath(root / n))
        (tmp / f"mix_{target.parent.name}_{n}").symlink_to(os.path.relpath(target, tmp))
    tmp.rename(out)


def _relocated(config: Path, work: Path) -> list[str]:
    """Overrides that put the config's relative data, eval, init and out paths under `work`."""
    import yaml

    doc = yaml.safe_load(config.read_text())
    over = []
    for key, value in (("out", doc.get("out")), ("data.path", doc.get("data", {}).get("path")),
                       ("model.init", doc.get("model", {}).get("init")), ("eval.data", doc.get("eval", {}).get("data"))):
        if value and not Path(value).is_absolute():
            over.append(f"{key}={work / value}")
    return over


def reproduce(work: Path, smoke: bool = False) -> Path:
    """Every step in order into work/data, work/runs and work/weights/tiny_nvs (returned)."""
    work = work.resolve()
    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    for name, scenes, args in DATASETS:
        if not (data / name).exists():
            if smoke:  # one scene, tiny images (the sizes' multiples of 14 and their aspect ratios kept)
                args = [a for a in args]
                i = args.index("--size")
                n = 3 if args[i + 1:i + 4] == VIEWS[1:] else 1
                args[i + 1:i + 1 + n] = ["28x28", "28x42", "42x28"][:n]
                if "--renderer" not in args:
                    args += ["--renderer", "gl"]
                scenes = 1
            _cli(["render-dataset", "--scenes", str(scenes), *args, "--out", str(data / name)])
    for name, parts in UNIONS:
        _link_union(data, name, parts)
    _link_nvs9(data)
    for config in STAGES:
        path = ROOT / "configs" / config
        over = _relocated(path, work)
        out = Path(next(o for o in over if o.startswith("out="))[4:])
        if (out / "model").exists():
            continue
        _cli(["train", str(path), *over, *(SMOKE_TRAIN if smoke else []), "--no-progress"])
    from distill.weights import pack_weights

    weights = work / "weights" / "tiny_nvs"
    if not (weights / "model.safetensors").exists():
        pack_weights(work / "runs" / "tiny_nvs_cpu_nvs9" / "model", weights)
    if not (weights / "match_head.safetensors").exists():
        match = [str(work / a) if a.startswith(("data/", "runs/")) else a for a in MATCH]
        _cli(["train-match", *match, "--weights", str(weights), *(SMOKE_MATCH if smoke else []), "--no-progress"])
        fine = [str(work / a) if a.startswith(("data/", "runs/")) else a for a in MATCH2]
        smoke_args = SMOKE_MATCH[2:] if smoke else []           # SMOKE_MATCH without its --steps
        for extra in (SMOKE_MATCH2_RUNS if smoke else MATCH2_RUNS):
            extra = [str(work / a) if a.startswith("runs/") else a for a in extra]
            _cli(["train-match", *fine, *extra, "--weights", str(weights), *smoke_args, "--no-progress"])
        later = [str(work / a) if a.startswith(("data/", "runs/")) else a for a in MATCH_LATER]
        for extra in LATER_ROUNDS:
            extra = [str(work / a) if a.startswith("runs/") else a for a in extra]
            if smoke:
                extra = extra[:extra.index("--steps")] + extra[extra.index("--steps") + 2:] + SMOKE_MATCH
            _cli(["train-match", *later, *extra, "--weights", str(weights), "--no-progress"])
        last = [str(work / a) if a.startswith(("data/", "runs/")) else a for a in ROUND6]
        if smoke:
            last = last[:last.index("--steps")] + last[last.index("--steps") + 2:] + SMOKE_MATCH
        _cli(["train-match", *last, "--weights", str(weights), "--no-progress"])
        for f in sorted((work / "runs" / "match6").glob("match_head.*")):
            shutil.copy2(f, weights / f.name)
    return weights


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=ROOT, help="folder for data/, runs/ and weights/ (default: here)")
    p.add_argument("--smoke", action="store_true", help="1 step a stage on one tiny scene a dataset")
    a = p.parse_args(argv)
    if a.smoke and a.work.resolve() == ROOT:
        p.error("--smoke writes tiny datasets and runs: give it a scratch folder, --work DIR")
    weights = reproduce(a.work, smoke=a.smoke)
    print(f"reproduce_weights: the weights are in {weights}; to ship them: cp {weights}/* "
          f"{ROOT / 'distill' / 'assets' / 'weights' / 'tiny_nvs'}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
