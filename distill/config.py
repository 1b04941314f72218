"""Training settings as dataclasses, read from YAML with `key.sub=value` command-line overrides (no eval)."""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .errors import DistillError


class ConfigError(DistillError):
    """A training config (file or override) that does not fit `TrainConfig`."""


# A config is a few hundred settings, a few KB; YAML parses a 16 MB file for minutes, so larger files are refused
# before they are read.
MAX_CONFIG_BYTES = 1 << 20


@dataclass
class DataConfig:
    """path: a scene folder with transforms.json (`distill render-dataset` output or nerfstudio / Blender), or a
    folder of such scene folders. Each sample is one scene and S + T distinct views of it."""

    path: str = ""
    source_views: int = 2
    target_views: int = 1
    max_scenes: int = 0  # 0 = every scene found
    min_source_views: int = 0  # > 0: each step draws S uniformly in [min_source_views, source_views] (seeded)
    allow_outside: bool = False  # read files a transforms.json names outside its scene folder
    # memory: every scene read at start, views drawn with replacement (distill.data.sampling.ViewSampler);
    # stream: scenes read when drawn, each once per epoch in a seeded order split over processes and
    # DataLoader workers, from shard folders / shard lists (distill.data.stream; README, "The 1B recipe")
    loader: str = "memory"
    workers: int = 0  # loader=stream: DataLoader worker processes per training process (0 = read in the loop)


@dataclass
class ModelConfig:
    """kind: "nvs" (model.nvs.VGGTNVS, trained to generate the target views) or "vggt" (model.VGGT, geometry
    losses on the source views only). init: a VGGT or VGGTNVS checkpoint to start from ("" = random init).
    warp: VGGTNVS blends the source pixels its predicted target depth points at (config nvs_warp, model.warp);
    warp_cameras: the source cameras the warp uses in training, the data's ("data"), the model's own
    predictions ("predicted"), or either with even odds per step ("mixed", drawn from torch's seeded RNG, so
    resumes repeat it), which teaches the blend to distrust sources its own cameras misplace."""

    kind: str = "nvs"
    config: str = "tiny"
    init: str = ""
    freeze_aggregator: bool = False
    enable_track: bool = False
    warp: bool = False
    warp_cameras: str = "data"
    condition: str = "rays"  # rays | reprojection: VGGTNVS config nvs_condition (see ReprojectionConfig)
    # comma-separated parameter-name prefixes that train (e.g. "camera_head"); everything else is frozen.
    # "" trains all (less freeze_aggregator). With no generative loss term an nvs model trains as VGGT alone
    # (no target frames), so a head can be trained without touching the generator.
    train_only: str = ""
    # the conv patch embedding's position features (model config patch_pos_embed): "" keeps the named config's,
    # "sincos" adds them (zero-initialised, so an init checkpoint without them computes what it did)
    patch_pos_embed: str = ""


@dataclass
class ReprojectionConfig:
    """model.condition=reprojection: how each step builds the reprojection the target frames are given
    (distill.teacher.reproject), from the same kinds of geometry inference will have.

    geometry: the data's depth and cameras ("data"), the model's own detached predictions ("predicted": one
    extra no-grad forward of the sources), or per step the model's own with probability predicted_share
    ("mixed", drawn from torch's seeded RNG, so resumes repeat it). The warp uses the same cameras and depth.
    Data geometry is perturbed, with probability `augment` per sample, as predicted geometry errs
    (distill.teacher.perturb_geometry): one depth scale factor in exp(+-scale_error), per-pixel multiplicative
    depth noise (sigma depth_noise), every source camera but the first turned about its own centre by up to
    rotation_deg (random axis) and its centre moved by up to `translation` (the sample's units: VGGT's scale),
    and each source but the first left out of the reprojection with probability drop_view. The consistency loss always compares with the clean data
    geometry's reprojection (oracle teacher), never with the perturbed input.

    geometry "solved": per sample with probability predicted_share, the geometry inference gives (distill eval
    --geometry predicted, solve_geometry): the model's depth at the solved per-view scales under the cameras that
    distill.camera_solver solves from the match head's correspondences (`match_head`), the targets' cameras as the
    data gives them; otherwise the data's, perturbed as above. The match head reads the aggregator's tokens, so
    train the generator alone with it (model.train_only=nvs): a changed aggregator would leave the head stale.
    With loss.teacher_geometry=predicted the consistency term then compares a sample given the solved geometry
    with that geometry's reprojection (what the mission asks: the generated views agree with the model's own
    geometry), and the others with the data's."""

    geometry: str = "data"
    predicted_share: float = 0.25
    match_head: str = ""          # geometry=solved: the folder of the match head ("" = model.init's folder)
    augment: float = 0.5
    scale_error: float = 0.1
    depth_noise: float = 0.01
    rotation_deg: float = 3.0
    translation: float = 0.03
    drop_view: float = 0.2


@dataclass
class LossConfig:
    """Weights of the terms in distill.losses (0 switches a term off)."""

    photometric: float = 1.0      # L1 + SSIM of generated target views against the true target images
    ssim_weight: float = 1.0
    ssim_window: int = 7
    target_depth: float = 0.1     # depth_agreement of the generated views' depth against true target depth
    consistency: float = 0.0      # masked L1 + SSIM against the teacher render (distill.teacher.ReprojectionTeacher)
    teacher_geometry: str = "predicted"  # the teacher's geometry: the model's own ('predicted') or the data's ('oracle')
    teacher_depth: float = 0.0    # depth_agreement against the teacher's depth on its valid pixels
    camera: float = 0.0           # VGGT losses on the source views (joint fine-tuning)
    depth: float = 0.0
    points: float = 0.0
    camera_gamma: float = 0.6
    conf_alpha: float = 0.2
    conf_max: float = 1e4         # bound on conf inside -alpha * log(conf) (see losses.confidence_regression)
    gradient_weight: float = 1.0


@dataclass
class OptimConfig:
    """AdamW with linear warmup then cosine decay to min_lr_ratio * lr; gradients clipped to grad_clip (0 = off).
    Weight decay applies to matrices and convolution kernels only (not to norms, biases or tokens)."""

    lr: float = 2e-4
    weight_decay: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.95
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0


@dataclass
class DistributedConfig:
    """How processes under torchrun share the model. ddp: a full copy per process, gradients all-reduced
    (the head-only recipe). fsdp: FSDP2 (`fully_shard`), every transformer block then the root sharded over the
    processes (weights, gradients and AdamW state split N ways: training the whole 1B model); parameters are
    gathered in bf16 when amp runs (CUDA), fp32 otherwise. Checkpoints hold full state dicts either way, so a
    run may resume under the other strategy or another process count (distill.parallel)."""

    strategy: str = "ddp"  # ddp | fsdp


@dataclass
class EvalConfig:
    """Geometry on a held-out split while training (off when `data` is empty): at every checkpoint, or every
    `every` steps, rank 0 scores the model as `distill eval-geometry` does (distill.geometry_eval: VGGT's pair
    protocol, median-scaled depth) on the first `views` views of each scene of `data` (`max_scenes`, 0 = all),
    appends a row to OUT/curve.jsonl (step, training minutes, metrics) and prints one line; the run's end prints
    the curve as a table. The evaluation leaves the training's random state and numbers as they were, and these
    settings may change on --resume."""

    data: str = ""
    every: int = 0                    # steps; 0 = at every checkpoint
    views: int = 8
    max_scenes: int = 0


@dataclass
class TrainConfig:
    """One training run. batch_size is the global batch: samples per step over all processes (it must divide
    by the number of processes). amp: bf16 autocast on CUDA; on the CPU everything runs in fp32."""

    out: str = "runs/train"
    steps: int = 1000
    stop_at: int = 0                  # > 0: end after this step, the lr schedule still over `steps` (a stopped run)
    batch_size: int = 1
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 1
    device: str = "auto"              # auto | cpu | cuda
    amp: bool = True
    gradient_checkpointing: bool = False
    threads: int = 0                  # torch CPU threads per process; 0 leaves torch's default
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    reprojection: ReprojectionConfig = field(default_factory=ReprojectionConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> "TrainConfig":
        problems = []
        if self.eval.every < 0 or self.eval.views < 2 or self.eval.max_scenes < 0:
            problems.append(f"eval.every={self.eval.every}, eval.views={self.eval.views}, eval.max_scenes="
                            f"{self.eval.max_scenes}: use every >= 0 (0: at each checkpoint), views >= 2 (camera "
                            "pairs) and max_scenes >= 0 (0: all)")
        if self.steps < 1 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            problems.append("steps, batch_size, checkpoint_every and log_every must be >= 1")
        if not 0 <= self.stop_at <= self.steps:
            problems.append(f"stop_at={self.stop_at}: use 0 (train to steps) or a step in 1..steps={self.steps}")
        if self.threads < 0:
            problems.append(f"threads={self.threads}: use 0 (torch's default) or a positive count")
        if self.data.max_scenes < 0:
            problems.append(f"data.max_scenes={self.data.max_scenes}: use 0 (every scene) or a positive count")
        if self.loss.ssim_window < 3 or self.loss.ssim_window % 2 == 0:
            problems.append(f"loss.ssim_window={self.loss.ssim_window}: use an odd window of at least 3, e.g. 7")
        if self.device not in ("auto", "cpu", "cuda"):
            problems.append(f"device={self.device!r}: use auto, cpu or cuda")
        if self.data.loader not in ("memory", "stream"):
            problems.append(f"data.loader={self.data.loader!r}: use memory or stream")
        if self.data.workers < 0 or (self.data.workers and self.data.loader != "stream"):
            problems.append(f"data.workers={self.data.workers}: use 0, or a positive count with data.loader=stream")
        if self.distributed.strategy not in ("ddp", "fsdp"):
            problems.append(f"distributed.strategy={self.distributed.strategy!r}: use ddp or fsdp")
        if self.model.kind not in ("nvs", "vggt"):
            problems.append(f"model.kind={self.model.kind!r}: use nvs or vggt")
        if self.model.warp_cameras not in ("data", "predicted", "mixed"):
            problems.append(f"model.warp_cameras={self.model.warp_cameras!r}: use data, predicted or mixed")
        if self.model.warp and self.model.kind != "nvs":
            problems.append("model.warp needs model.kind=nvs")
        if self.model.patch_pos_embed not in ("", "none", "sincos"):
            problems.append(f"model.patch_pos_embed={self.model.patch_pos_embed!r}: use sincos, none or \"\" "
                            "(the named config's)")
        if self.model.condition not in ("rays", "reprojection"):
            problems.append(f"model.condition={self.model.condition!r}: use rays or reprojection")
        if self.model.condition == "reprojection" and self.model.kind != "nvs":
            problems.append("model.condition=reprojection needs model.kind=nvs")
        r = self.reprojection
        if r.geometry not in ("data", "predicted", "mixed", "solved"):
            problems.append(f"reprojection.geometry={r.geometry!r}: use data, predicted, mixed or solved")
        if r.geometry == "solved":
            trains_aggregator = not self.model.freeze_aggregator and (
                not self.model.train_only or any(x.strip().startswith("aggregator")
                                                 for x in self.model.train_only.split(",")))
            if trains_aggregator:
                problems.append("reprojection.geometry=solved: the match head reads the aggregator's tokens; train "
                                "the generator alone (model.train_only=nvs) or set model.freeze_aggregator=true")
            if not (r.match_head or self.model.init):
                problems.append("reprojection.geometry=solved: set reprojection.match_head (a folder with "
                                "match_head.safetensors) or model.init")
        if not (0 <= r.predicted_share <= 1 and 0 <= r.augment <= 1 and 0 <= r.drop_view < 1):
            problems.append("reprojection: predicted_share and augment in [0, 1], drop_view in [0, 1)")
        if min(r.scale_error, r.depth_noise, r.rotation_deg, r.translation) < 0:
            problems.append("reprojection: scale_error, depth_noise, rotation_deg and translation must be >= 0")
        if self.data.min_source_views < 0 or self.data.min_source_views > self.data.source_views:
            problems.append(f"data.min_source_views={self.data.min_source_views}: use 0 (always source_views) or "
                            f"1..source_views ({self.data.source_views})")
        if self.data.source_views < 1 or self.data.target_views < 0:
            problems.append("data.source_views must be >= 1 and data.target_views >= 0")
        lc = self.loss
        generative = lc.photometric or lc.consistency or lc.target_depth or lc.teacher_depth
        if self.model.kind == "nvs" and generative and self.data.target_views < 1:
            problems.append("model.kind=nvs with a generative loss (photometric, consistency, target_depth, "
                            "teacher_depth) needs data.target_views >= 1")
        if not 0 <= self.optim.min_lr_ratio <= 1 or self.optim.lr <= 0 or self.optim.warmup_steps < 0:
            problems.append("optim: lr > 0, warmup_steps >= 0 and 0 <= min_lr_ratio <= 1")
        if not self.data.path:
            problems.append("data.path is empty: set it in the YAML file or as data.path=FOLDER")
        if problems:
            raise ConfigError("config: " + "; ".join(problems))
        return self


def to_dict(cfg) -> dict:
    """A config as plain YAML-able data."""
    return dataclasses.asdict(cfg)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, key: str, from_text: bool):
    """`value` as type `tp` (int, float, bool, str or a dataclass); text from the command line is parsed by type."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or (from_text and str(value).lower() in ("none", "null")):
            return None
        return _coerce(value, args[0], key, from_text)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if from_text and str(value).lower() in ("true", "yes", "on", "1", "false", "no", "off", "0"):
            return str(value).lower() in ("true", "yes", "on", "1")
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if from_text:
            try:
                return int(str(value).replace("_", ""))
            except ValueError:
                pass
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads 1e-4 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
        if from_text:
            return str(value)
    else:
        raise ConfigError(f"{key}: unsupported field type {tp!r}")
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}; fix the value in the YAML file or override")


def _build(cls, data: dict, prefix: str = ""):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping of settings, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown setting; known ones here: {', '.join(sorted(names))}")
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value or {}, f"{prefix}{name}.")
        else:
            kwargs[name] = _coerce(value, tp, prefix + name, from_text=False)
    return cls(**kwargs)


def apply_override(cfg, text: str) -> None:
    """Set `key.sub=value` on a config in place; the value is parsed by the field's declared type."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value, e.g. optim.lr=1e-4 or data.path=data/train")
    key, value = text.split("=", 1)
    parts = key.strip().split(".")
    target = cfg
    for i, part in enumerate(parts):
        if not dataclasses.is_dataclass(target) or part not in {f.name for f in dataclasses.fields(target)}:
            known = ", ".join(f.name for f in dataclasses.fields(target)) if dataclasses.is_dataclass(target) else ""
            raise ConfigError(f"override {key!r}: no setting {'.'.join(parts[:i + 1])!r}; known: {known}")
        if i < len(parts) - 1:
            target = getattr(target, part)
    tp = typing.get_type_hints(type(target))[parts[-1]]
    if dataclasses.is_dataclass(tp):
        raise ConfigError(f"override {key!r}: is a group of settings; set one of its fields, e.g. {key}.<name>=...")
    setattr(target, parts[-1], _coerce(value.strip(), tp, key, from_text=True))


def load_config(path: str | Path | None, overrides: list[str] = ()) -> TrainConfig:
    """TrainConfig from a YAML file (None: the defaults) with overrides applied, validated."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found; pass a YAML file such as configs/tiny_nvs.yaml")
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{p}: {size / 2**20:.1f} MB, over the limit of {MAX_CONFIG_BYTES >> 20} MB for a "
                              "config; a config holds settings only (pass data as data.path=FOLDER)")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    cfg = _build(TrainConfig, data)
    for text in overrides:
        apply_override(cfg, text)
    return cfg.validate()
