"""Train the match head (per-pixel descriptors for the camera solver) on exact correspondences of rendered
scenes, the model frozen; see distill.train_match. Example (the shipped head):

  distill train-match --data data/train_m30 data/train_m90 data/train_mvar --out runs/match --steps 4000 \\
      --eval-data data/eval_noise_arc30
"""
from __future__ import annotations

import argparse
from dataclasses import fields

from ..train_match import MatchTrainSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = MatchTrainSettings()
    p.add_argument("--data", nargs="+", required=True, metavar="FOLDER", help="dataset folders (render-dataset)")
    p.add_argument("--weights", default="", help="the frozen model (default: the shipped weights)")
    p.add_argument("--out", default=d.out, help=f"run folder (default: {d.out})")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no log lines on stderr")
    for f in fields(MatchTrainSettings):
        if f.name in ("data", "weights", "out"):
            continue
        p.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name),
                       help=f"(default: {getattr(d, f.name)!r})")


def run(args: argparse.Namespace) -> int:
    from ..train_match import train_matcher

    st = MatchTrainSettings(**{f.name: getattr(args, f.name) for f in fields(MatchTrainSettings)})
    out = train_matcher(st, resume=args.resume, progress=not args.no_progress)
    print(f"train-match: the head is in {out}")
    return 0
