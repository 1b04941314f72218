"""`VGGT`: the aggregator composed with the camera, depth, point and track heads, and its weight loading."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch
from torch import Tensor, nn

from .aggregator import Aggregator
from .camera_head import CameraHead
from .config import VGGTConfig, get_config
from .dpt_head import DPTHead
from .errors import ShapeError
from .track_head import TrackHead
from .weights import NO_CONFIG_HINT, WeightsError, compare_state_dict, find_weights, new_file_mode, read_state_dict


POSITION_PREFIX = "aggregator.patch_embed.position."
# glibc serves allocations above its mmap threshold from mmap, so freeing them returns the memory; by default the
# threshold climbs to the largest block freed (up to 32 MiB), after which the forward's large tensors come from the
# heap, whose freed pages stay resident and fragment: the resident peak grows well past what is alive (the 1B depth
# head over 4 frames of 224²: 189 MiB by default, 121 MiB with the threshold fixed). infer() fixes it once.
MMAP_THRESHOLD = 64 * 1024
_malloc_fixed = False


def fix_malloc_threshold() -> bool:
    """Pin glibc's mmap threshold at MMAP_THRESHOLD (mallopt M_MMAP_THRESHOLD) for this process, once; True when
    set. Changes where memory comes from, never a number; a no-op off glibc or where the user set
    MALLOC_MMAP_THRESHOLD_ themselves."""
    global _malloc_fixed
    if _malloc_fixed or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return _malloc_fixed
    _malloc_fixed = True
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-3, MMAP_THRESHOLD))  # M_MMAP_THRESHOLD = -3
    except (OSError, AttributeError):
        return False


class VGGT(nn.Module):
    """Visual Geometry Grounded Transformer. `VGGT()` is the official VGGT-1B architecture; its state dict
    has the release's 1797 keys, so the official checkpoint loads with `strict=True`.

    `VGGT(config, **overrides)` takes a VGGTConfig or a name in `model.CONFIGS` ("vggt-1b", "tiny", ...);
    the overrides are VGGTConfig fields, including the release's own arguments (img_size, patch_size,
    embed_dim, enable_camera, enable_point, enable_depth, enable_track).
    """

    def __init__(self, config: VGGTConfig | str | None = None, **overrides) -> None:
        super().__init__()
        c = get_config(config if config is not None else "vggt-1b", **overrides)
        self.config = c
        dim = 2 * c.embed_dim
        dpt = dict(patch_size=c.patch_size, out_channels=c.dpt_out_channels, layers=c.dpt_layers,
                   chunk_frames=c.dpt_chunk_frames)
        self.aggregator = Aggregator(c)
        self.camera_head = CameraHead(dim, c.camera_trunk_depth, c.camera_num_heads, c.mlp_ratio,
                                      c.init_values) if c.enable_camera else None
        self.point_head = DPTHead(dim, output_dim=4, activation="inv_log", conf_activation="expp1",
                                  features=c.dpt_features, **dpt) if c.enable_point else None
        self.depth_head = DPTHead(dim, output_dim=2, activation="exp", conf_activation="expp1",
                                  features=c.dpt_features, **dpt) if c.enable_depth else None
        self.track_head = TrackHead(dim, features=c.track_features, iterations=c.track_iterations,
                                    stride=c.track_stride, corr_levels=c.corr_levels, corr_radius=c.corr_radius,
                                    hidden=c.track_hidden, depth=c.tracker_depth, num_heads=c.tracker_num_heads,
                                    num_virtual_tracks=c.num_virtual_tracks, **dpt) if c.enable_track else None
        # on CUDA the aggregator runs under bf16 autocast (fp16 where bf16 is unsupported); heads stay fp32
        self.cuda_autocast = True

    # ------------------------------------------------------------------ construction and weights

    @classmethod
    def from_config(cls, config: VGGTConfig | str, **overrides) -> "VGGT":
        """A randomly initialised model of a named (see `model.CONFIGS`) or given config."""
        return cls(config, **overrides)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, config: VGGTConfig | str | None = None,
                        device: str | torch.device = "cpu") -> "VGGT":
        """Load a local checkpoint: a .pt/.pth state dict (or a dict holding it under "model" or
        "state_dict"), a .safetensors file, or a folder with config.json and model.safetensors / model.pt.

        The config comes from `config`, else the config.json beside the file (or in the folder), else the official
        VGGT-1B.
        Raises WeightsError (a ValueError) naming the file and the first missing, unexpected and mis-shaped
        keys. Never downloads. Returns the model in eval mode, fp32, on `device`.
        """
        weights_file, file_config = find_weights(path)
        hint = "" if config is not None or file_config else NO_CONFIG_HINT
        if config is None:
            known = set(VGGTConfig.__dataclass_fields__)
            config = VGGTConfig().replace(**{k: v for k, v in file_config.items() if k in known})
        state_dict = read_state_dict(weights_file)
        state_dict = {k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}
        with torch.device("meta"):
            model = cls(config)
        problem = compare_state_dict(state_dict, model._expected_shapes())
        if problem:
            raise WeightsError(f"{weights_file}: not a checkpoint of this VGGT config: {problem}{hint}")
        model.load_state_dict(state_dict, strict=True, assign=True)
        return model.to(device).eval()

    def save_pretrained(self, folder: str | os.PathLike, state_dict: dict | None = None) -> Path:
        """Write config.json and model.safetensors into `folder` (each to a temporary name given the umask's mode,
        then renamed). `state_dict`: the weights to write instead of this module's own (e.g. the full state of a
        sharded copy)."""
        from safetensors.torch import save_file
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        sd = self.state_dict() if state_dict is None else state_dict
        tensors = {k: v.detach().contiguous().cpu() for k, v in sd.items()}
        for name, write in (("model.safetensors", lambda f: save_file(tensors, f)),
                            ("config.json", lambda f: Path(f).write_text(json.dumps(self.config.to_dict(),
                                                                                     indent=2)))):
            # named as distill.fsio names temporaries (".NAME.distill-tmp-PID-TOKEN"): a killed run's leftover is
            # recognised and swept by `distill train`, and nothing else is
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}.distill-tmp-{os.getpid()}-")
            os.close(fd)
            try:
                write(tmp)
                os.chmod(tmp, new_file_mode())  # mkstemp's 0600 would outlive the rename
                os.replace(tmp, folder / name)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        return folder

    def _expected_shapes(self) -> dict[str, torch.Size]:
        return {k: v.shape for k, v in self.state_dict().items()}

    def _fill_position(self, state_dict):
        """A checkpoint saved without the conv patches' position embedding (config patch_pos_embed) for a model
        with one: the embedding keeps its zero initialisation, so the model computes what the checkpoint did.
        Other state dicts pass unchanged."""
        position = getattr(self.aggregator.patch_embed, "position", None)
        if position is None or not isinstance(state_dict, dict) or \
                any(str(k).startswith(POSITION_PREFIX) for k in state_dict):
            return state_dict
        own = {POSITION_PREFIX + k: v for k, v in position.state_dict().items()}
        if any(v.is_meta for v in own.values()):
            return state_dict
        return {**state_dict, **own}

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As nn.Module's; with strict=True a mismatch raises WeightsError naming the first missing,
        unexpected and mis-shaped keys instead of a RuntimeError listing all of them. A checkpoint without the
        patch position embedding loads into a model with one (see _fill_position)."""
        state_dict = self._fill_position(state_dict)
        if strict:
            problem = compare_state_dict(state_dict, self._expected_shapes())
            if problem:
                raise WeightsError(f"state dict does not fit this VGGT config: {problem}")
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    # ------------------------------------------------------------------ forward

    def _check_inputs(self, images: Tensor, query_points: Tensor | None) -> tuple[Tensor, Tensor | None]:
        if not isinstance(images, Tensor):
            raise TypeError(f"images must be a torch.Tensor, got {type(images).__name__}")
        if images.dim() == 4:
            images = images[None]
        p = self.config.patch_size
        if (images.dim() != 5 or images.shape[2] != 3 or images.shape[1] < 1
                or images.shape[3] % p or images.shape[4] % p or images.shape[3] == 0 or images.shape[4] == 0):
            raise ShapeError(f"images must have shape [S, 3, H, W] or [B, S, 3, H, W] with H and W positive "
                             f"multiples of {p}, got {list(images.shape)} (see model.preprocess_images)")
        if not images.is_floating_point():
            raise ValueError(f"images must be floating point in [0, 1], got {images.dtype}")
        if query_points is None:
            return images, None
        if not isinstance(query_points, Tensor):
            raise TypeError(f"query_points must be a torch.Tensor, got {type(query_points).__name__}")
        if query_points.dim() == 2:
            query_points = query_points[None].expand(images.shape[0], -1, -1)
        b = images.shape[0]
        if query_points.dim() != 3 or query_points.shape[-1] != 2 or query_points.shape[0] != b \
                or query_points.shape[1] < 1:
            raise ShapeError(f"query_points must have shape [N, 2] or [B={b}, N, 2] (pixels of the first "
                             f"frame), got {list(query_points.shape)}")
        if self.track_head is not None:
            # the tracker's correlation pyramid halves the half-resolution feature map corr_levels - 1 times
            need = 2 * 2 ** (self.config.corr_levels - 1)
            if min(images.shape[-2:]) < need:
                raise ShapeError(f"tracking needs images at least {need} pixels on each side (a {self.config.corr_levels}"
                                 f"-level correlation pyramid at half resolution), got {list(images.shape[-2:])}")
        return images, query_points.to(device=images.device, dtype=torch.float32)

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> dict:
        """images [S, 3, H, W] or [B, S, 3, H, W] in [0, 1]; query_points [N, 2] or [B, N, 2] pixels (x, y)
        in the first frame. Returns

        - pose_enc [B, S, 9] (last iteration) and pose_enc_list (one per iteration): see model.decode_pose;
        - depth [B, S, H, W, 1], depth_conf [B, S, H, W];
        - world_points [B, S, H, W, 3] (world = first camera), world_points_conf [B, S, H, W];
        - with query_points: track [B, S, N, 2] pixels, vis [B, S, N], conf [B, S, N];
        - in eval mode, images [B, S, 3, H, W] (the input), as the release.

        Differentiable with respect to images and parameters (camera and track iterations are detached
        from one another, as released). Heads run in fp32; on CUDA the aggregator runs in bf16 autocast.
        """
        images, query_points = self._check_inputs(images, query_points)
        c = self.config
        keep: set[int] = set()
        if self.camera_head is not None:
            keep.add(c.depth - 1)
        if self.depth_head is not None or self.point_head is not None or (
                self.track_head is not None and query_points is not None):
            keep.update(c.dpt_layers)

        device_type = images.device.type
        if device_type == "cuda" and self.cuda_autocast:
            amp = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            with torch.autocast("cuda", dtype=amp):
                layers = self.aggregator(images, keep=keep, store_dtype=amp)
        else:
            layers = self.aggregator(images, keep=keep)
        start = self.aggregator.patch_start_idx

        out: dict = {}
        with torch.autocast(device_type, enabled=False):
            images32 = images.float()
            if self.camera_head is not None:
                # only the camera tokens leave the token dtype (a full fp32 copy of a layer is GBs at 200 frames)
                pose_list = self.camera_head(layers[-1][:, :, :1].float(), c.camera_iterations)
                out["pose_enc"] = pose_list[-1]
                out["pose_enc_list"] = pose_list
            if self.depth_head is not None:
                out["depth"], out["depth_conf"] = self.depth_head(layers, images32, start)
            if self.point_head is not None:
                out["world_points"], out["world_points_conf"] = self.point_head(layers, images32, start)
            if self.track_head is not None and query_points is not None:
                tracks, out["vis"], out["conf"] = self.track_head(layers, images32, start, query_points)
                out["track"] = tracks[-1]
        if not self.training:
            out["images"] = images
        return out

    @torch.inference_mode()
    def infer(self, images: Tensor, query_points: Tensor | None = None) -> dict:
        """`forward` in eval mode under torch.inference_mode (no gradients, least memory: see fix_malloc_threshold)."""
        fix_malloc_threshold()
        was_training = self.training
        self.eval()
        try:
            return self(images, query_points)
        finally:
            self.train(was_training)
