"""Train VGGTNVS (or VGGT) on rendered datasets: a YAML config, `key.sub=value` overrides, exact --resume.

Examples:
  distill train configs/tiny_nvs.yaml data.path=data/train steps=2000
  distill train configs/tiny_nvs.yaml data.path=data/train --resume      # continue after a crash or kill
  distill train configs/tiny_nvs.yaml data.path=data/train steps=4000 --extend   # a finished run, longer
  python -m torch.distributed.run --standalone --nproc_per_node=2 -m distill train configs/tiny_nvs.yaml
  distill train configs/tiny_nvs_cpu_geometry_arc.yaml eval.data=data/eval_varied   # + a held-out geometry curve
Writes checkpoint.pt, metrics.jsonl, config.yaml and model/ (the final weights) into `out`; with eval.data, the
held-out geometry at each checkpoint (cameras AUC / RRA / RTA, depth AbsRel / δ1) against training minutes in
curve.jsonl, one line per evaluation on stderr and the table at the end. Flags and KEY=VALUE overrides may come in
any order. A run folder may be moved or copied and resumed there (out=, log_every, checkpoint_every and eval.* may
change on --resume; what is computed may not).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="YAML file of distill.config.TrainConfig settings (see configs/)")
    p.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="settings that replace the file's, e.g. optim.lr=1e-4 data.path=data/train steps=500")
    p.add_argument("--resume", action="store_true", help="continue from out/checkpoint.pt exactly")
    p.add_argument("--extend", action="store_true",
                   help="continue the checkpoint to a larger steps=N (only steps may differ; a warm restart of "
                        "the learning-rate schedule)")
    p.add_argument("--overwrite", action="store_true", help="start over, replacing a run already in out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..config import ConfigError, load_config
    from ..train import CURVE, curve_markdown, train

    cfg = load_config(args.config, args.overrides)
    if args.extend and args.overwrite:
        raise ConfigError("--extend and --overwrite: pick one (extend continues the run, overwrite starts over)")
    record = train(cfg, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress,
                   extend=args.extend)
    if record and int(os.environ.get("RANK", "0")) == 0:  # torchrun: one line per run, not one per process
        if cfg.eval.data and (table := curve_markdown(Path(cfg.out) / CURVE)):
            print(f"train: held-out geometry on {cfg.eval.data} against training time ({CURVE}):\n{table}")
        print(f"train: step {record['step']} loss {record['loss']:.5f}; checkpoint and model in {cfg.out}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # a torchrun worker, its process group already destroyed and every output written (atomically): end here.
        # gloo's threads torn down in interpreter finalisation can abort a finished worker ("terminate called
        # without an active exception", SIGABRT: seen once in CI on a 2-process FSDP resume), which torchrun would
        # report as a failed run
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0
