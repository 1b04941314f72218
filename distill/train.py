"""Training loop: AdamW + warmup/cosine, AMP, DDP, atomic checkpoints with exact resume, JSONL metrics; samples
come from distill.data.sampling. Run it as `distill train CONFIG [key=value ...] [--resume]`, under torchrun as
`python -m torch.distributed.run ... -m distill train CONFIG ...`.

Exact resume: a checkpoint after step k holds the model, optimiser, scheduler, the torch / numpy / python RNG
states, the view sampler's generator and position (data.loader=stream: the stream position), and the config;
metrics.jsonl is cut back to step k on resume, so on the CPU (same thread count) the resumed loss sequence equals
an uninterrupted run's bit for bit.
DDP: every process draws the same global batch from the same sampler and keeps its slice, and losses are
per-sample means, so N processes at global batch B follow one process at batch B (up to float rounding).
FSDP (distributed.strategy=fsdp, distill.parallel): the same batches, the model sharded instead of copied;
checkpoints are gathered into the unsharded layout, so they load under either strategy and into one process.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from . import losses, parallel
from .config import ConfigError, LossConfig, TrainConfig, to_dict
from .data.sampling import ViewSampler, collate, load_scenes, make_sample
from .data.stream import SceneStream, list_scenes
from .errors import DistillError
from .fsio import (OutputError, atomic_text, atomic_write, check_output, clean_leftovers, output_lock,
                   report_leftovers)

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
CURVE = "curve.jsonl"  # eval.data: held-out geometry against training minutes, one row per evaluation
RUN_MARKER = ".distill-run"  # in out: the run files below are this tool's (out may hold the user's files too)
RUN_FILES = (CHECKPOINT, METRICS, CURVE, "config.yaml", "model", "tensorboard")
CURVE_KEYS = ("rra15", "rta15", "rra30", "rta30", "auc5", "auc15", "auc30", "absrel_frame", "delta1_frame",
              "chamfer_rel")

# objective(model, batch, amp) -> (loss [] to minimise, metrics {name: [] tensor}); `amp` is a context factory
Objective = Callable[[nn.Module, dict, Callable], tuple[Tensor, dict]]
# teacher(batch, model outputs) -> {"rgb", "valid", "depth"} renders of the target cameras (see make_objective)
Teacher = Callable[[dict, dict], dict]


# ------------------------------------------------------------------------------------------ model + objective
def build_model(cfg: TrainConfig) -> nn.Module:
    """The model the config names, initialised from model.init when given (strict, see model.nvs)."""
    from model import VGGT, WeightsError
    from model.nvs import VGGTNVS
    from model.weights import find_weights, read_state_dict

    cls = VGGTNVS if cfg.model.kind == "nvs" else VGGT
    try:
        extra = {"nvs_warp": True} if cfg.model.warp else {}
        if cfg.model.kind == "nvs" and cfg.model.condition != "rays":
            extra["nvs_condition"] = cfg.model.condition
        if cfg.model.patch_pos_embed:
            extra["patch_pos_embed"] = cfg.model.patch_pos_embed
        model = cls(cfg.model.config, enable_track=cfg.model.enable_track,
                    gradient_checkpointing=cfg.gradient_checkpointing, **extra)
    except ValueError as exc:
        raise ConfigError(f"model.config={cfg.model.config!r}: {exc}") from None
    if cfg.model.init:
        try:
            weights, _ = find_weights(cfg.model.init)
            sd = read_state_dict(weights)
            model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
        except (WeightsError, FileNotFoundError) as exc:
            raise DistillError(f"model.init={cfg.model.init}: {exc}") from None
    if cfg.model.freeze_aggregator:
        for p in model.aggregator.parameters():
            p.requires_grad_(False)
    if cfg.model.train_only:
        prefixes = tuple(x.strip() for x in cfg.model.train_only.split(",") if x.strip())
        names = [n for n, _ in model.named_parameters()]
        unmatched = [x for x in prefixes if not any(n.startswith(x) for n in names)]
        if unmatched:
            raise ConfigError(f"model.train_only: {unmatched[0]!r} names no parameter; parameter names start with "
                              f"{', '.join(sorted({n.split('.')[0] for n in names}))}")
        for n, p in model.named_parameters():
            p.requires_grad_(n.startswith(prefixes))
    return model


def _geometry_terms(out: dict, batch: dict, lc: LossConfig) -> dict[str, Tensor]:
    from model import encode_pose

    terms = {}
    h, w = batch["images"].shape[-2:]
    if lc.camera:
        gt = encode_pose(batch["cam_from_world"], batch["K"], (h, w))
        terms["camera"] = losses.camera_loss(out["pose_enc_list"], gt, gamma=lc.camera_gamma)["loss_camera"]
    conf = dict(alpha=lc.conf_alpha, conf_max=lc.conf_max, gradient_weight=lc.gradient_weight)
    if lc.depth:
        terms["depth"] = losses.depth_loss(out["depth"], out["depth_conf"], batch["depth"], batch["valid"],
                                           **conf)["loss_depth"]
    if lc.points:
        terms["points"] = losses.points_loss(out["world_points"], out["world_points_conf"], batch["points"],
                                             batch["valid"], **conf)["loss_points"]
    return terms


def make_objective(cfg: TrainConfig, teacher: Teacher | None = None) -> Objective:
    """The training objective for cfg.model.kind: nvs = photometric + target depth (+ consistency and teacher
    depth with a `teacher`) (+ VGGT terms), vggt = VGGT terms on the source views. Generic over the model: it
    only calls model(images[, target_cameras=..., source_cameras=...]).

    teacher(batch, out) -> {"rgb": [B, T, 3, H, W], "valid": [B, T, H, W] bool, "depth": [B, T, H, W] (optional)}
    is the teacher render of each target camera (e.g. distill.teacher from the predicted geometry), in the
    batch's frame and scale; it is called under no_grad with the model's outputs `out` for the batch.
    """
    lc = cfg.loss
    needs_depth = lc.depth or lc.points or (cfg.model.kind == "nvs" and lc.target_depth)
    weights = {"photometric": lc.photometric, "target_depth": lc.target_depth, "camera": lc.camera,
               "depth": lc.depth, "points": lc.points, "consistency": lc.consistency,
               "teacher_depth": lc.teacher_depth}
    # the heads the terms read (VGGTNVS computes only these; VGGT computes all); a teacher may read any
    heads = {"rgb"} | {name for name, w in (("camera", lc.camera), ("point", lc.points),
                                            ("depth", lc.depth or lc.target_depth or lc.teacher_depth)) if w}
    # an oracle teacher reads no output, nor does the solved geometry's (its reprojection is the reference)
    if teacher is not None and getattr(teacher, "geometry", None) != "oracle" and cfg.reprojection.geometry != "solved":
        heads |= {"camera", "depth", "point"}
    if cfg.model.kind == "vggt" and not (lc.camera or lc.depth or lc.points):
        raise ConfigError("model.kind=vggt: loss.camera, loss.depth and loss.points are all 0; set one above 0")
    if (lc.consistency or lc.teacher_depth) and (teacher is None or cfg.model.kind != "nvs"):
        raise ConfigError("loss.consistency / loss.teacher_depth need model.kind=nvs and a teacher render; "
                          "set model.kind=nvs or the two weights to 0")

    generative = cfg.model.kind == "nvs" and bool(lc.photometric or lc.consistency or lc.target_depth
                                                  or lc.teacher_depth)
    conditioned = generative and cfg.model.condition == "reprojection"
    if conditioned and cfg.reprojection.geometry != "predicted" and not needs_depth:
        needs_depth = True  # the data's geometry is the reprojection's
    matcher: dict = {}  # geometry=solved: the match head, loaded at the first step (it needs the model's config)

    def objective(model: nn.Module, batch: dict, amp) -> tuple[Tensor, dict]:
        if needs_depth and not bool(batch["has_depth"].all()):
            raise DistillError("data: a scene has no depth but a depth loss is on (or the reprojection is built from "
                               "the data's depth); use rendered data with depth or set loss.target_depth=0 "
                               "loss.depth=0 loss.points=0 reprojection.geometry=predicted")
        h, w = batch["images"].shape[-2:]
        clean, info = None, {}  # the clean data reprojection when this step built one; reprojection metrics
        with amp():
            if conditioned:
                known, given_depth, rep_in, clean, info = _reprojection_input(model, batch, cfg, matcher)
                out = model(batch["images"], target_cameras=(batch["target_K"], batch["target_cam_from_world"]),
                            source_cameras=known, heads=heads, target_reprojection=rep_in, source_depth=given_depth)
            elif cfg.model.kind == "nvs" and not generative:  # VGGT alone: no target frames
                out = model(batch["images"], heads=heads - {"rgb"})
            elif cfg.model.kind == "nvs":
                use_data = cfg.model.warp_cameras == "data" or (cfg.model.warp_cameras == "mixed"
                                                                 and bool(torch.rand(()) < 0.5))
                known = (batch["K"], batch["cam_from_world"]) if use_data else None
                out = model(batch["images"], target_cameras=(batch["target_K"], batch["target_cam_from_world"]),
                            source_cameras=known, heads=heads)
            else:
                out = model(batch["images"])
        terms = _geometry_terms(out, batch, lc)
        metrics = dict(info)
        if generative:
            rgb = out["rgb"].float().flatten(0, 1)
            gt = batch["target_images"].flatten(0, 1)
            if lc.photometric:
                terms["photometric"] = losses.photometric(rgb, gt, lc.ssim_weight, lc.ssim_window)
            if lc.target_depth:
                terms["target_depth"] = losses.depth_agreement(out["target_depth"][..., 0].float(),
                                                               batch["target_depth"])
            metrics["psnr"] = losses.psnr(rgb, gt)
            if teacher is not None:
                with torch.no_grad():
                    if clean is not None and (getattr(teacher, "geometry", None) == "oracle"
                                              or cfg.reprojection.geometry == "solved"):
                        ref = {"rgb": clean.rgb.to(rgb.device), "valid": clean.valid.to(rgb.device),
                               "depth": clean.depth.to(rgb.device)}
                    else:
                        ref = teacher(batch, {k: v.detach() if isinstance(v, Tensor) else v for k, v in out.items()})
                t_rgb, t_valid = ref["rgb"].flatten(0, 1), ref["valid"].flatten(0, 1)
                if lc.consistency:
                    terms["consistency"] = losses.consistency(rgb, t_rgb, t_valid, lc.ssim_weight, lc.ssim_window)
                if lc.teacher_depth:
                    terms["teacher_depth"] = losses.depth_agreement(out["target_depth"][..., 0].float(),
                                                                    ref["depth"], ref["valid"])
                metrics["consistency_psnr"] = losses.psnr(rgb, t_rgb, t_valid)
        loss = sum(weights[k] * v for k, v in terms.items())
        metrics.update({f"loss_{k}": v.detach() for k, v in terms.items()})
        return loss, metrics

    return objective


def _solved_geometry(model: nn.Module, images: Tensor, cfg: TrainConfig, matcher: dict, solve: Tensor):
    """reprojection.geometry=solved: for each sample b with solve[b], the model's depth at the solved per-view
    scales and the cameras distill.camera_solver solves from the match head's correspondences (as distill eval
    --geometry predicted builds them); None for the others. Returns [(K [S, 3, 3], cam_from_world [S, 3, 4],
    depth [S, H, W]) or None] and the share of source views the solver posed."""
    from model import decode_pose

    from .camera_solver import SolverError, solve_cameras
    from .correspondence import describe, load_matcher

    core = getattr(model, "module", model)
    if "head" not in matcher:
        folder = cfg.reprojection.match_head or str(Path(cfg.model.init) if Path(cfg.model.init).is_dir()
                                                    else Path(cfg.model.init).parent)
        try:
            matcher["head"] = load_matcher(folder, core.config, device=images.device)
        except DistillError as exc:
            raise ConfigError(f"reprojection.match_head: {exc}") from None
    head = matcher["head"]
    out, posed, total = [], 0, 0
    for b in range(images.shape[0]):
        if not bool(solve[b]):
            out.append(None)
            continue
        with torch.no_grad():
            g = core(images[b:b + 1], heads={"camera", "depth"})
            E_p, K_p = decode_pose(g["pose_enc"].float(), tuple(images.shape[-2:]))
            depth = g["depth"][0, ..., 0].float()
            desc = describe(core, head, images[b]).cpu()
        try:
            sol = solve_cameras(desc, depth.cpu(), K_p[0].cpu(), E_p[0].cpu(), float(head.temperature.detach()))
            K, E, d = sol.K, sol.cam_from_world, depth.cpu() * sol.depth_scales[:, None, None]
            posed += sum(s != "head" for s in sol.source)
        except SolverError:  # e.g. one source view: the camera head's pose, as solve_geometry falls back
            K, E, d = K_p[0].cpu(), E_p[0].cpu(), depth.cpu()
            posed += 1
        total += images.shape[1]
        out.append((K.float(), E.float(), d.float()))
    return out, posed / max(total, 1)


def _reprojection_input(model: nn.Module, batch: dict, cfg: TrainConfig, matcher: dict | None = None):
    """The geometry a reprojection-conditioned step is given, as inference will give it: (source cameras and
    source depth for the warp, target_reprojection dict, the clean data reprojection or None, metrics). See
    ReprojectionConfig."""
    from model import decode_pose

    from .teacher import perturb_geometry, reproject, reproject_outputs

    rc = cfg.reprojection
    images, tK, tE = batch["images"], batch["target_K"], batch["target_cam_from_world"]
    size = tuple(batch["target_images"].shape[-2:])
    predicted = rc.geometry == "predicted" or (rc.geometry == "mixed" and bool(torch.rand(()) < rc.predicted_share))
    dev = images.device
    solved = [None] * images.shape[0]
    solved_info = {}
    if rc.geometry == "solved":
        solve = torch.rand(images.shape[0]) < rc.predicted_share
        if bool(solve.any()):
            solved, share = _solved_geometry(model, images, cfg, {} if matcher is None else matcher, solve)
            solved_info = {"reprojection_solved_posed": torch.tensor(share)}
    if predicted:
        core = getattr(model, "module", model)  # no DDP bookkeeping for a forward without gradients
        with torch.no_grad():
            g = core(images, heads={"camera", "depth"})
        E, K = decode_pose(g["pose_enc"].detach().float(), tuple(images.shape[-2:]))
        r = reproject_outputs(g, images, tK, tE, size=size)
        info = {"reprojection_predicted": torch.tensor(1.0)}
        d = g["depth"].detach().float()[..., 0]
        return (K, E), d, r.to(dev).model_input(), None, {**info, "reprojection_valid": r.valid.float().mean()}
    depth, K, E = batch["depth"].float(), batch["K"].float(), batch["cam_from_world"].float()
    perturbed = torch.rand(images.shape[0]) < rc.augment
    d2, E2, K2 = depth.clone(), E.clone(), K.clone()
    for b in torch.nonzero(perturbed)[:, 0].tolist():
        if solved[b] is None:
            d2[b], E2[b] = perturb_geometry(depth[b].cpu(), E[b].cpu(), scale_error=rc.scale_error,
                                            depth_noise=rc.depth_noise, rotation_deg=rc.rotation_deg,
                                            translation=rc.translation, drop_view=rc.drop_view)
    for b, geo in enumerate(solved):
        if geo is not None:
            K2[b], E2[b], d2[b] = (x.to(K2) for x in geo)
    r = reproject(images, d2, K2, E2, tK, tE, size=size)
    changed = bool(perturbed.any()) or any(geo is not None for geo in solved)
    clean = r if not changed else reproject(images, depth, K, E, tK, tE, size=size)
    if rc.geometry == "solved" and cfg.loss.teacher_geometry == "predicted" and changed:
        # the consistency term's reference: the model's own geometry where the sample was given it (the
        # reprojection it was conditioned on), the data's elsewhere
        own = torch.tensor([geo is not None for geo in solved])
        pick = lambda a, b: torch.where(own.view(-1, *([1] * (a.dim() - 1))).to(a.device), a, b)  # noqa: E731
        clean = type(r)(*(pick(a, b) for a, b in zip((r.rgb, r.depth, r.hit, r.valid, r.confidence),
                                                     (clean.rgb, clean.depth, clean.hit, clean.valid,
                                                      clean.confidence))))
    info = {"reprojection_predicted": torch.tensor(float(sum(geo is not None for geo in solved)) / len(solved)),
            "reprojection_valid": r.valid.float().mean(), **solved_info}
    return (K2.to(dev), E2.to(dev)), d2.to(dev), r.to(dev).model_input(), clean, info


# ------------------------------------------------------------------------------------------ optimisation
def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.dim() >= 2 and "token" not in name else no_decay).append(p)
    o = cfg.optim
    groups = [{"params": decay, "weight_decay": o.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=o.lr, betas=(o.beta1, o.beta2))


def lr_factor(step: int, total: int, warmup: int, min_ratio: float) -> float:
    """Linear warmup over `warmup` steps (step 0 at 1/warmup), then cosine from 1 to `min_ratio` at `total`."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ------------------------------------------------------------------------------------------ state on disk
def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                       "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(x):
    return tuple(_as_tuple(v) for v in x) if isinstance(x, (list, tuple)) else x


CHECKPOINT_KEYS = ("step", "model", "optimizer", "scheduler", "sampler", "rng", "config")
RNG_KEYS = ("torch", "python", "numpy")


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary file in the same folder, fsync, then os.replace (distill.fsio.atomic_write):
    never half a checkpoint. A disk without room for it beside the previous one is refused before the write, and
    one that fills during it (torch.save says only `[enforce fail at inline_container.cc]`) is the same one-line
    DiskFullError (distill.diskspace); the previous checkpoint is intact either way."""
    from .diskspace import check_free, disk_full_as_error, tensor_bytes, torch_save

    what, hint = f"the checkpoint of step {state.get('step')}", "train into another out=FOLDER"
    check_free(path, tensor_bytes(state), f"{what} (the previous one stays until it is written)", hint)
    with disk_full_as_error(path, f"{what} was not written, the previous checkpoint is intact", hint):
        atomic_write(path, lambda tmp: torch_save(state, tmp))


def load_checkpoint(path: Path) -> dict:
    """A checkpoint's state, on the CPU (load_state_dict moves tensors to the model's and optimiser's device).
    One without what an exact resume needs (the RNG states, the sampler, ...) is refused."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user problem
        raise DistillError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {str(exc)[:120]}); "
                           "delete it to start over") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if not missing:
        missing = [f"rng.{k}" for k in RNG_KEYS if not isinstance(state["rng"], dict) or k not in state["rng"]]
    if missing:
        raise DistillError(f"{path}: not a checkpoint an exact resume can continue (no {', '.join(missing)}); "
                           "train into another out=FOLDER or pass --overwrite to start over")
    state["rng"]["python"] = _as_tuple(state["rng"]["python"])
    return state


def _rewrite_metrics(path: Path, last_step: int) -> None:
    """Keep the metric lines of steps <= last_step (a resumed run writes the rest again); drops a torn line."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    atomic_text(path, "".join(k + "\n" for k in kept))


def _with_defaults(saved: dict, defaults: dict) -> dict:
    """A checkpoint's config with the settings added since it was written at their defaults."""
    out = dict(saved)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = _with_defaults(out[k], v)
    return out


# where the run lives, how often it reports and how the work is laid out over processes, not what is computed: a
# resume may change them (a run folder moved or copied keeps going; out= is where it is now)
LAYOUT_SETTINGS = ("out ", "log_every ", "checkpoint_every ", "distributed.strategy ", "data.workers ", "eval.")


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k} ({vb!r} in the checkpoint, {va!r} now)")
    return out


def _check_run_folder(out: Path, resume: bool) -> None:
    """Refuse, before any work, an out= whose run files (RUN_FILES: a config.yaml, a checkpoint.pt, ...) this
    tool did not write: without RUN_MARKER they are the user's, or a run of a distill before the marker, which
    --resume may continue (its checkpoint is loaded and checked before anything is written)."""
    if (out / RUN_MARKER).is_file() and not (out / RUN_MARKER).is_symlink():
        return
    present = [n for n in RUN_FILES if os.path.lexists(out / n)]
    if not present or (resume and (out / CHECKPOINT).is_file() and not (out / CHECKPOINT).is_symlink()):
        return
    import shlex
    paths = " ".join(shlex.quote(str(out / n)) for n in present)
    raise OutputError(f"out={out}: holds {', '.join(present)} but no {RUN_MARKER}, so not a run of this distill; "
                      "train into another out=FOLDER, pass --resume to continue a run of an older distill, or if "
                      f"they are not yours, remove them by hand (rm -r {paths})")


# ------------------------------------------------------------------------------------------ the loop
class _Dist:
    """Process group from torchrun's environment (gloo on the CPU, NCCL on CUDA); world 1 without it."""

    def __init__(self, device_kind: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.active = self.world > 1
        if self.active and not dist.is_initialized():
            if device_kind == "cuda":
                torch.cuda.set_device(self.local_rank)
            dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")

    def mean(self, values: Tensor) -> Tensor:
        if self.active:
            values = values.clone()
            dist.all_reduce(values)
            values /= self.world
        return values

    def close(self) -> None:
        if self.active and dist.is_initialized():
            dist.destroy_process_group()


def _device(cfg: TrainConfig, local_rank: int) -> torch.device:
    from .devices import resolve_device

    return resolve_device(cfg.device, "device=", index=local_rank)


def train(cfg: TrainConfig, resume: bool = False, overwrite: bool = False, progress: bool = True,
          objective: Objective | None = None, model: nn.Module | None = None,
          teacher: Teacher | None = None, extend: bool = False) -> dict:
    """Run (or continue, with `resume`) the training `cfg` describes; returns the last step's metrics.

    `extend` (implies `resume`): continue a run, finished or not, to a larger `cfg.steps` than its checkpoint's
    config names; every other setting must match. The learning-rate schedule becomes that of a run planned for
    the new number of steps (a warm restart: the rate rises from where the old schedule left it to the new
    schedule's value at the current step); data order and random state continue exactly.

    Writes into cfg.out: checkpoint.pt (every checkpoint_every steps and at the end), metrics.jsonl (one JSON
    line per logged step: step, loss, the loss terms, lr, grad_norm, seconds), config.yaml, and model/
    (config.json + model.safetensors of the final weights, see VGGT.save_pretrained), and with eval.data
    curve.jsonl (the held-out geometry at each evaluation against training minutes; see EvalConfig), and
    RUN_MARKER, which makes those files its own: an out= holding them without it is refused. `model` /
    `objective` replace the ones the config names (tests train other models through the same machinery);
    `teacher` feeds the consistency terms (see make_objective).
    """
    if cfg.eval.data and not Path(cfg.eval.data).is_dir():  # before any output or minutes of work
        raise ConfigError(f"eval.data={cfg.eval.data}: no such folder; render a held-out split (e.g. "
                          "`distill render-dataset ... --seed 1000 --out data/eval`) or drop eval.data")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    ckpt_path, metrics_path = out / CHECKPOINT, out / METRICS
    device_kind = _device(cfg, 0).type
    ddp = _Dist(device_kind)
    resume = resume or extend
    held = contextlib.ExitStack()
    try:
        if cfg.eval.data and ddp.active and cfg.distributed.strategy == "fsdp":
            raise ConfigError(f"eval.data: not with distributed.strategy=fsdp over {ddp.world} processes (one "
                              "process cannot run a sharded model alone); drop eval.data and score the "
                              "checkpoints with `distill eval-geometry`")
        if ddp.rank == 0:  # one run per out: a second is refused; a stale lock is taken over, leftovers removed
            check_output(out, (cfg.data.path, cfg.model.init or None), overwrite=True, folder=False, what="out=")
            if note := held.enter_context(output_lock(out, "out=")):
                print(f"train: {note}", file=sys.stderr)
            report_leftovers(clean_leftovers(out, [CHECKPOINT, METRICS, CURVE, "config.yaml"])
                             + clean_leftovers(out / "model", ["model.safetensors", "config.json"]), "train")
            _check_run_folder(out, resume)
        device = _device(cfg, ddp.local_rank)
        if cfg.batch_size % ddp.world:
            raise ConfigError(f"batch_size={cfg.batch_size} does not divide among {ddp.world} processes; "
                              f"use a multiple of {ddp.world}")
        if ckpt_path.exists() and not (resume or overwrite):
            raise DistillError(f"{ckpt_path}: a run is already there; pass --resume to continue it, --overwrite to "
                               "start over, or another out=FOLDER")
        if ddp.rank == 0:
            out.mkdir(parents=True, exist_ok=True)
            if overwrite and not resume:
                for p in (ckpt_path, metrics_path, out / CURVE):
                    p.unlink(missing_ok=True)
        if ddp.active:
            dist.barrier()

        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        model = model if model is not None else build_model(cfg)
        model.to(device).train()
        use_amp = cfg.amp and device.type == "cuda"
        sharded = ddp.active and cfg.distributed.strategy == "fsdp"  # one process: the model as it is
        if sharded:
            parallel.shard(model, device, bf16=use_amp)
        if teacher is None and (cfg.loss.consistency or cfg.loss.teacher_depth):
            from .teacher import ReprojectionTeacher
            if cfg.loss.teacher_geometry not in ("predicted", "oracle"):
                raise ConfigError(f"loss.teacher_geometry={cfg.loss.teacher_geometry!r}: expected 'predicted' (the "
                                  "model's own depth and cameras) or 'oracle' (the dataset's)")
            teacher = ReprojectionTeacher(cfg.loss.teacher_geometry)
        objective = objective or make_objective(cfg, teacher)
        patch = getattr(getattr(model, "config", None), "patch_size", 14)
        views = cfg.data.source_views + cfg.data.target_views
        fewest = cfg.data.min_source_views or cfg.data.source_views
        stream = cfg.data.loader == "stream"
        if stream:  # scenes read when drawn (distill.data.stream)
            sampler = SceneStream(list_scenes(cfg.data.path, cfg.data.max_scenes), views, cfg.seed, patch,
                                  cfg.data.allow_outside, ddp.rank, ddp.world)
        else:
            scenes = load_scenes(cfg.data.path, patch, cfg.data.max_scenes, cfg.data.allow_outside)
            sampler = ViewSampler([len(s.images) for s in scenes], views, cfg.seed,
                                  [tuple(s.images.shape[2:]) for s in scenes])
        if not stream and sampler.left_out and ddp.rank == 0:
            print(f"train: {len(sampler.left_out)} of {len(scenes)} scenes have fewer than {views} views "
                  "(source_views + target_views) and are left out", file=sys.stderr)
        optimizer = make_optimizer(model, cfg)
        o = cfg.optim
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, cfg.steps, o.warmup_steps, o.min_lr_ratio))

        step = 0
        train_seconds = 0.0  # the step loop's wall-clock time over every session of this run, evaluations left out
        if resume and ckpt_path.exists():
            state = load_checkpoint(ckpt_path)
            train_seconds = float(state.get("train_seconds", 0.0))
            diff = _config_diff(to_dict(cfg), _with_defaults(state["config"], to_dict(TrainConfig())))
            diff = [d for d in diff if not d.startswith(LAYOUT_SETTINGS + ("stop_at ",))]  # a stopped run goes on
            if extend:
                diff = [d for d in diff if not d.startswith("steps ")]
                if cfg.steps <= int(state["step"]):
                    raise ConfigError(f"--extend: steps={cfg.steps} does not go past the checkpoint's step "
                                      f"{int(state['step'])}; pass a larger steps=N")
            if diff:
                raise ConfigError(f"--resume: the config differs from the checkpoint's in {'; '.join(diff[:3])}; "
                                  "resume with the same config (only steps=N may grow, with --extend) or train "
                                  "into another out=FOLDER")
            if sharded:
                parallel.load_full_state(model, optimizer, state["model"], state["optimizer"])
            else:
                model.load_state_dict(state["model"])
                optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            sampler.load_state_dict(state["sampler"])
            _set_rng_state(state["rng"])
            step = int(state["step"])
            if extend:  # the saved rates are the old schedule's: put this step on the new one
                factor = lr_factor(step, cfg.steps, o.warmup_steps, o.min_lr_ratio)
                for group, base in zip(optimizer.param_groups, scheduler.base_lrs):
                    group["lr"] = base * factor
        elif extend:
            raise DistillError(f"--extend: no checkpoint in {out} to extend; train it first (or drop --extend)")
        elif resume and ddp.rank == 0:
            print(f"train: no checkpoint in {out}; starting from step 0", file=sys.stderr)
        if ddp.rank == 0:  # the first write of a run file: mark them ours
            atomic_text(out / RUN_MARKER, "the run files here were written by distill train\n")
            _rewrite_metrics(metrics_path, step)
            _rewrite_metrics(out / CURVE, step)
            atomic_text(out / "config.yaml", _yaml(to_dict(cfg)))

        net = model
        if ddp.active and not sharded:
            net = nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)

        def amp():
            return torch.autocast("cuda", dtype=torch.bfloat16) if use_amp else contextlib.nullcontext()

        params = [p for p in model.parameters() if p.requires_grad]
        writer = _tensorboard(out) if ddp.rank == 0 else None
        bar = None
        if progress and ddp.rank == 0:
            from tqdm import tqdm
            bar = tqdm(total=cfg.stop_at or cfg.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
        per_rank = cfg.batch_size // ddp.world
        end = cfg.stop_at or cfg.steps  # the last step of this run; the schedule runs over cfg.steps
        reader = sampler.reader(cfg.data.workers) if stream and step < end else None
        record: dict = {}
        with open(metrics_path, "a") if ddp.rank == 0 else contextlib.nullcontext() as log:
            while step < end:
                t0 = time.perf_counter()
                if stream:  # this process's share of the global batch, its views already drawn, in draw order
                    picks = [(next(reader)[1], list(range(views))) for _ in range(per_rank)]
                    sampler.position += cfg.batch_size
                else:
                    picks = [(scenes[i], v) for i, v in
                             sampler.draw(cfg.batch_size)[ddp.rank * per_rank:(ddp.rank + 1) * per_rank]]
                S = cfg.data.source_views
                if fewest < S:  # the same draw on every process (same seed): one S per global batch
                    S = int(torch.randint(fewest, S + 1, (1,)))
                if len({sc.images.shape[2:] for sc, _ in picks}) > 1:  # the memory sampler never mixes sizes
                    sizes = ", ".join(f"{sc.name} {sc.images.shape[3]}x{sc.images.shape[2]}" for sc, _ in picks)
                    raise DistillError(f"data.loader=stream: one batch holds scenes of different image sizes "
                                       f"({sizes}); bring the set to one size or use data.loader=memory")
                batch = collate([make_sample(sc, v[:S] + v[cfg.data.source_views:], S) for sc, v in picks], device)
                loss, metrics = objective(net, batch, amp)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = parallel.full_norm(torch.nn.utils.clip_grad_norm_(
                    params, o.grad_clip if o.grad_clip > 0 else float("inf")))
                optimizer.step()
                lr = optimizer.param_groups[0]["lr"]  # the rate this step used
                scheduler.step()
                step += 1
                names = ["loss", "grad_norm", *metrics]
                values = ddp.mean(torch.stack([loss.detach().float(), grad_norm.float(),
                                               *(v.detach().float() for v in metrics.values())])).cpu()
                if not torch.isfinite(values[0]):  # the mean over processes: every process stops here
                    raise DistillError(f"step {step}: the loss is {float(values[0])}; lower optim.lr or check the "
                                       f"data (the last checkpoint, step {step - step % cfg.checkpoint_every}, is intact)")
                if step % cfg.log_every == 0 or step == end:
                    record = {"step": step, **{k: float(v) for k, v in zip(names, values)}, "lr": lr,
                              "seconds": time.perf_counter() - t0}
                    if log is not None:
                        log.write(json.dumps(record) + "\n")
                        log.flush()
                    if writer is not None:
                        for k, v in record.items():
                            if k != "step":
                                writer.add_scalar(k, v, step)
                if bar is not None:
                    bar.set_postfix(loss=f"{float(values[0]):.4f}")
                    bar.update(1)
                if step % cfg.checkpoint_every == 0 or step == end:
                    if sharded:  # a collective: every rank gathers, rank 0 keeps the result
                        model_sd, optim_sd = parallel.full_state(model, optimizer)
                    elif ddp.rank == 0:
                        model_sd, optim_sd = model.state_dict(), optimizer.state_dict()
                    if ddp.rank == 0:
                        save_checkpoint(ckpt_path, {
                            "step": step, "model": model_sd, "optimizer": optim_sd,
                            "scheduler": scheduler.state_dict(), "sampler": sampler.state_dict(),
                            "rng": _rng_state(), "config": to_dict(cfg),
                            "train_seconds": train_seconds + time.perf_counter() - t0})
                train_seconds += time.perf_counter() - t0
                every = cfg.eval.every or cfg.checkpoint_every
                if cfg.eval.data and ddp.rank == 0 and (step % every == 0 or step == end):
                    _evaluate_into_curve(model, cfg, step, train_seconds / 60, device, out / CURVE, bar)
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        if hasattr(model, "save_pretrained"):
            final = parallel.full_state(model)[0] if sharded else None
            if ddp.rank == 0:
                model.save_pretrained(out / "model", *([final] if sharded else []))
        if ddp.active:
            dist.barrier()
        return record
    finally:
        held.close()
        ddp.close()


def _evaluate_into_curve(model: nn.Module, cfg: TrainConfig, step: int, minutes: float, device: torch.device,
                         path: Path, bar) -> dict:
    """eval.data: the model's geometry on the held-out split (distill.geometry_eval), appended to `path` and
    printed in one line (through the progress bar when there is one); the random state is restored after, so
    training draws what it would have drawn without the evaluation."""
    from .geometry_eval import GeometrySettings, evaluate_geometry

    rng = _rng_state()
    try:
        with torch.no_grad():
            table = evaluate_geometry(model, cfg.eval.data, GeometrySettings(
                views=cfg.eval.views, max_scenes=cfg.eval.max_scenes, allow_outside=cfg.data.allow_outside),
                device=str(device), progress=False)
    finally:
        model.train()
        _set_rng_state(rng)
    r = table.rows["model"]
    row = {"step": step, "minutes": round(minutes, 4), "data": cfg.eval.data, "pairs": r["pairs"],
           **{k: float(r[k]) for k in CURVE_KEYS}}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
    line = (f"eval step {step} ({minutes:.1f} training min) on {cfg.eval.data}: cameras AUC@30 {r['auc30']:.1f} "
            f"RRA@15 {r['rra15']:.1f} RTA@15 {r['rta15']:.1f}; depth AbsRel {r['absrel_frame']:.3f} "
            f"δ1 {r['delta1_frame']:.1f}")
    (bar.write if bar is not None else lambda m: print(m, file=sys.stderr))(line)
    return row


def curve_markdown(path: Path) -> str:
    """The rows of a run's curve.jsonl as a markdown table (step, training minutes, cameras, depth); "" without
    it. Cameras in percent (VGGT's pair protocol), depth AbsRel after per-frame median scaling, δ1 in percent."""
    if not Path(path).exists():
        return ""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    if not rows:
        return ""
    head = "| step | training min | RRA@15 | RTA@15 | AUC@5 | AUC@15 | AUC@30 | AbsRel | δ1 |"
    out = [head, "|---" * 9 + "|"]
    for r in rows:
        out.append(f"| {r['step']} | {r['minutes']:.1f} | {r['rra15']:.1f} | {r['rta15']:.1f} | {r['auc5']:.1f} | "
                   f"{r['auc15']:.1f} | {r['auc30']:.1f} | {r['absrel_frame']:.3f} | {r['delta1_frame']:.1f} |")
    return "\n".join(out)


def _yaml(data: dict) -> str:
    import yaml
    return yaml.safe_dump(data, sort_keys=False)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # TensorBoard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))


if __name__ == "__main__":  # the old entry; a silent no-op would leave a launcher script waiting for nothing
    sys.exit("python -m distill.train: moved; run `python -m distill train CONFIG ...` (torchrun: `python -m "
             "torch.distributed.run ... -m distill train CONFIG ...`)")


__all__ = ["train", "make_objective", "build_model", "lr_factor", "save_checkpoint", "load_checkpoint",
           "curve_markdown"]
