"""The `distill` command line: one subcommand per job; bad input becomes one line on stderr and exit code 2."""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module exposing add_arguments(parser) and run(args) -> int
COMMANDS = {
    "demo": ("distill.commands.demo", "the whole path on a procedural scene: out/demo/report.html"),
    "reconstruct": ("distill.commands.reconstruct", "photos or a video -> VGGT cameras, depth, mesh, exports, report"),
    "render-dataset": ("distill.commands.render_dataset", "render procedural scenes to a nerfstudio-style dataset"),
    "train": ("distill.commands.train", "train VGGTNVS / VGGT from a YAML config (exact --resume, torchrun DDP)"),
    "eval": ("distill.commands.eval", "evaluate novel views on held-out scenes (PSNR, SSIM, consistency, TSED)"),
    "eval-geometry": ("distill.commands.eval_geometry",
                      "evaluate cameras, depth and points on scenes with cameras (RRA/RTA/AUC, AbsRel, Chamfer)"),
    "export": ("distill.commands.export", "reconstruct a textured mesh and export GLB, OBJ, PLY, COLMAP, transforms.json"),
    "refine": ("distill.commands.refine", "optimise a baked texture against the source views through Mitsuba (prb)"),
    "bench": ("distill.bench", "print benchmark tables (render, zoo, model, bake, tradeoff, reproject, speedup)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="distill", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _is_user_error(exc: BaseException) -> bool:
    import torch
    return isinstance(exc, (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
                            IsADirectoryError, PermissionError, MemoryError, torch.OutOfMemoryError))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("distill: interrupted", file=sys.stderr)
        return 130
    except BaseException as exc:  # noqa: BLE001 - the CLI's one place for turning errors into exit codes
        if isinstance(exc, SystemExit):
            raise
        if _is_user_error(exc):
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if isinstance(exc, (MemoryError,)) or type(exc).__name__ == "OutOfMemoryError":
                msg = f"out of memory ({msg}); use fewer frames, smaller images or a smaller --chunk"
            print(f"distill {args.command}: error: {msg}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
