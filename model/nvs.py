"""`VGGTNVS`: VGGT plus a generative head; target cameras enter as Plücker-ray frames of the same transformer.
Paths of target cameras (interpolation, orbits, offsets) are in model.cameras."""
from __future__ import annotations

import math
import os
from collections.abc import Collection

import torch
from torch import Tensor, nn

from .aggregator import IMAGE_MEAN, IMAGE_STD
from .cameras import decode_pose, plucker_rays
from .config import VGGTConfig
from .dpt_head import DPTHead
from .errors import ShapeError
from .vggt import VGGT
from .warp import FEATURES as WARP_FEATURES
from .warp import consensus, fit_depth_scale, warp_sources
from .weights import NO_CONFIG_HINT, WeightsError, compare_state_dict, find_weights, read_state_dict

NEW_PREFIX = "nvs."  # every parameter VGGT lacks lives under this prefix
BLEND_PREFIXES = ("nvs.blend.", "nvs.blend_generated.")  # the nvs_warp blend network
REPROJECTION_PREFIXES = ("nvs.reprojection_embed.", "nvs.blend_consensus.")  # new with nvs_condition="reprojection"
REPROJECTION_CHANNELS = 6  # what a target frame's reprojection gives per pixel: rgb, depth, valid, confidence
BLEND_EXTRA = 2  # nvs_condition="reprojection": blend inputs per target pixel (validity, depth disagreement)
# inputs added by nvs_condition="reprojection" to layers an older checkpoint has: zero columns on load
_PADDED_INPUTS = ("nvs.blend.0.weight", "nvs.blend_generated.weight")
HEADS = ("camera", "depth", "point", "track", "rgb")  # what `VGGTNVS.forward(heads=...)` can compute


def target_rays(K: Tensor, cam_from_world: Tensor, height: int, width: int) -> Tensor:
    """Ray maps of target cameras for `VGGTNVS`: K [B, T, 3, 3], cam_from_world [B, T, 3, 4] relative to the
    first source camera at VGGT's scale (docs/conventions.md) -> [B, T, 6, H, W] (unit direction, moment)."""
    return plucker_rays(K, cam_from_world, height, width)


class VGGTNVS(VGGT):
    """VGGT with novel-view synthesis (the VGGT paper's NVS design).

    Each target camera is a Plücker ray map [6, H, W] embedded by a patch convolution (`nvs.ray_embed`, the
    aggregator's patch size) into patch tokens; with the camera and register tokens of the aggregator's
    "other frames" plus a learned offset (`nvs.camera_token`, `nvs.register_token`) it joins the source frames
    as an extra frame of the same alternating frame / global attention. Global attention is joint: sources
    attend to targets too, so with targets the source outputs are not those of VGGT alone; with T = 0 they
    are exactly VGGT's. An RGB head (`nvs.rgb_head`: a DPT feature head, then `nvs.rgb_out`: conv, ReLU, conv,
    sigmoid) reads the target frames; the shared depth head gives their depth and confidence.

    With `config.nvs_warp` the model also shows what its own geometry says each target pixel sees: the target
    depth it predicts lifts every pixel into the scene, `model.warp` samples each source image where that point
    lands (with a visibility test against the source depth it predicts), and a small per-pixel blend network
    (`nvs.blend` per source, shared over sources, and `nvs.blend_generated`) weighs the source samples
    against the generated colour (softmax). Where no source sees the point the generated colour is all there
    is. The warp needs the target cameras as matrices (`target_cameras`) and uses the predicted source
    cameras unless `source_cameras` are given; gradients reach the depth head through the sample positions.
    Before warping, the predicted depths are scaled by the one factor per sample that makes the sources agree
    best (`model.warp.fit_depth_scale`, +-`nvs_warp_scale_span`): the depth head's estimate of VGGT's scale
    normalisation is the largest error of a small model, and cameras given from data are at the data's scale.

    With `config.nvs_condition = "reprojection"` each target frame is also given what the geometry already shows
    from its camera (`target_reprojection`: the source depth maps rendered into it, e.g. by
    `distill.teacher.reproject`): its rgb, depth, validity and confidence enter the target's patch tokens through
    `nvs.reprojection_embed` (a patch convolution beside `nvs.ray_embed`, zero-initialised), and the warp takes
    the reprojected depth wherever it is valid (the model's own target depth elsewhere, brought to the
    reprojection's scale by the median ratio over the valid pixels) and the given `source_depth` for visibility;
    the blend networks see the validity and the disagreement between the two depths, and where the
    reprojection is valid the consensus of the sources that see the point is one more candidate
    (`nvs.blend_consensus`). The generator's job becomes keeping what the geometry shows and
    filling what it cannot: consistency by construction, not only by a loss.

    Weights: `load_state_dict` takes a VGGT state dict of the same config (every VGGT key strictly into the
    shared part; the `nvs.*` parameters keep their initialisation and are reported as missing keys) or a full
    VGGTNVS state dict (strict; one saved without `nvs_warp` loads into an `nvs_warp` model, whose blend
    network keeps its initialisation). New parameters are initialised as: ray_embed and the RGB head with PyTorch's
    default (Kaiming-uniform) init, the token offsets with zeros, the blend network's last layers with zeros
    (every usable candidate weighs the same at first).
    """

    def __init__(self, config: VGGTConfig | str | None = None, **overrides) -> None:
        super().__init__(config, **overrides)
        c = self.config
        self.nvs = nn.Module()
        self.nvs.ray_embed = nn.Conv2d(6, c.embed_dim, kernel_size=c.patch_size, stride=c.patch_size)
        self.nvs.camera_token = nn.Parameter(torch.zeros(1, 1, 1, c.embed_dim))
        self.nvs.register_token = nn.Parameter(torch.zeros(1, 1, c.num_register_tokens, c.embed_dim))
        self.nvs.rgb_head = DPTHead(2 * c.embed_dim, patch_size=c.patch_size, features=c.dpt_features,
                                    out_channels=c.dpt_out_channels, layers=c.dpt_layers,
                                    chunk_frames=c.dpt_chunk_frames, feature_only=True)
        f = c.dpt_features
        self.nvs.rgb_out = nn.Sequential(nn.Conv2d(f, f // 2, 3, padding=1), nn.ReLU(), nn.Conv2d(f // 2, 3, 1))
        if c.nvs_warp:
            if not (c.enable_depth and c.enable_camera):
                raise ValueError("nvs_warp needs the depth and camera heads (enable_depth, enable_camera)")
            extra = BLEND_EXTRA if c.nvs_condition == "reprojection" else 0
            self.nvs.blend = nn.Sequential(nn.Conv2d(f + WARP_FEATURES + extra, f // 2, 3, padding=1), nn.ReLU(),
                                           nn.Conv2d(f // 2, 1, 1))
            self.nvs.blend_generated = nn.Conv2d(f + extra, 1, 3, padding=1)
            for layer in (self.nvs.blend[-1], self.nvs.blend_generated):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
            if extra:  # the reprojection's columns start at zero: a rays-only blend is this one at init
                with torch.no_grad():
                    self.nvs.blend[0].weight[:, f + WARP_FEATURES:] = 0
                # one more candidate where the reprojection is valid: the mean of the sources that see the point
                self.nvs.blend_consensus = nn.Sequential(nn.Conv2d(f + 4 + extra, f // 2, 3, padding=1), nn.ReLU(),
                                                         nn.Conv2d(f // 2, 1, 1))
                nn.init.zeros_(self.nvs.blend_consensus[-1].weight)
                nn.init.zeros_(self.nvs.blend_consensus[-1].bias)
        if c.nvs_condition == "reprojection":
            self.nvs.reprojection_embed = nn.Conv2d(REPROJECTION_CHANNELS, c.embed_dim, c.patch_size,
                                                    stride=c.patch_size)
            nn.init.zeros_(self.nvs.reprojection_embed.weight)  # zero: a rays-only checkpoint behaves as before
            nn.init.zeros_(self.nvs.reprojection_embed.bias)

    # ------------------------------------------------------------------ weights

    @classmethod
    def from_vggt(cls, vggt: VGGT) -> "VGGTNVS":
        """A VGGTNVS of `vggt`'s config holding its weights (copied); new parameters initialised."""
        model = cls(vggt.config)
        model.load_state_dict(vggt.state_dict())
        return model

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, config: VGGTConfig | str | None = None,
                        device: str | torch.device = "cpu") -> "VGGTNVS":
        """Load a local VGGT or VGGTNVS checkpoint (formats as `VGGT.from_pretrained`); eval mode, fp32."""
        weights_file, file_config = find_weights(path)
        hint = "" if config is not None or file_config else NO_CONFIG_HINT
        if config is None:
            known = set(VGGTConfig.__dataclass_fields__)
            config = VGGTConfig().replace(**{k: v for k, v in file_config.items() if k in known})
        state_dict = {k: v.float() if v.is_floating_point() else v for k, v in read_state_dict(weights_file).items()}
        if hint:  # the assumed 1B config: check the shared part's shapes on the meta device before building it
            with torch.device("meta"):
                shapes = VGGT(config)._expected_shapes()
            bad = [k for k, v in state_dict.items() if k in shapes and tuple(v.shape) != tuple(shapes[k])]
            if bad or not any(k in shapes for k in state_dict):
                first = f"first mis-shaped {bad[0]!r}" if bad else "no key in common"
                raise WeightsError(f"{weights_file}: not a checkpoint of the official VGGT-1B config ({len(bad)} "
                                   f"mis-shaped keys; {first}){hint}")
        model = cls(config)
        try:
            model.load_state_dict(state_dict)
        except WeightsError as exc:
            raise WeightsError(f"{weights_file}: {exc}{hint}") from None
        return model.to(device).eval()

    def shared_keys(self) -> list[str]:
        """The state-dict keys VGGT of this config has (everything not under `nvs.`)."""
        return [k for k in self.state_dict() if not k.startswith(NEW_PREFIX)]

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """A VGGT state dict (strictly into the shared part) or a VGGTNVS one (strictly into all). Returns
        nn.Module's (missing_keys, unexpected_keys): with a VGGT state dict, missing_keys are the `nvs.*` keys,
        which keep their current values. Raises WeightsError naming the first bad key otherwise."""
        expected = self._expected_shapes()
        state_dict = self._upgrade(self._fill_position(state_dict), expected)
        if strict:
            if not any(str(k).startswith(NEW_PREFIX) for k in state_dict):
                expected = {k: v for k, v in expected.items() if not k.startswith(NEW_PREFIX)}
            elif not any(str(k).startswith(BLEND_PREFIXES) for k in state_dict):
                expected = {k: v for k, v in expected.items() if not k.startswith(BLEND_PREFIXES)}
            problem = compare_state_dict(state_dict, expected)
            if problem:
                raise WeightsError(f"state dict fits neither VGGT nor VGGTNVS of this config: {problem}")
        return nn.Module.load_state_dict(self, state_dict, strict=False, assign=assign)

    def _upgrade(self, state_dict, expected: dict) -> dict:
        """A rays-only VGGTNVS state dict for a reprojection model: the reprojection embedding and the consensus
        blend keep their initialisation and the blend layers' new input columns are zero, so without a
        reprojection the model computes what the checkpoint did, and with one nothing before the blend changes
        (the warp then takes the reprojected depth). Other state dicts pass unchanged."""
        if self.config.nvs_condition != "reprojection" or not isinstance(state_dict, dict) or \
                not any(str(k).startswith(NEW_PREFIX) for k in state_dict) or \
                any(str(k).startswith(REPROJECTION_PREFIXES) for k in state_dict):
            return state_dict
        own = self.state_dict()
        sd = dict(state_dict)
        sd.update({k: own[k] for k in own if k.startswith(REPROJECTION_PREFIXES)})
        for k in _PADDED_INPUTS:
            v = sd.get(k)
            if isinstance(v, Tensor) and k in expected and v.dim() == 4 and v.shape[1] < expected[k][1] and \
                    (v.shape[0], *v.shape[2:]) == (expected[k][0], *expected[k][2:]):
                sd[k] = torch.cat((v, v.new_zeros(v.shape[0], expected[k][1] - v.shape[1], *v.shape[2:])), dim=1)
        return sd

    def freeze_aggregator(self, frozen: bool = True) -> None:
        """Stop (or restart) gradients to the shared aggregator; the `nvs.*` token parameters stay trainable."""
        for p in self.aggregator.parameters():
            p.requires_grad_(not frozen)

    # ------------------------------------------------------------------ forward

    def _aggregate(self, images: Tensor, rays: Tensor | None, keep: set[int],
                   store_dtype: torch.dtype | None, reprojection: Tensor | None = None) -> list[Tensor | None]:
        """The aggregator's forward with T ray frames after the S image frames: per layer [B, S+T, P, 2C]."""
        agg = self.aggregator
        b, s, _, h, w = images.shape
        t = 0 if rays is None else rays.shape[1]
        mean = torch.tensor(IMAGE_MEAN, device=images.device, dtype=images.dtype).view(1, 1, 3, 1, 1)
        std = torch.tensor(IMAGE_STD, device=images.device, dtype=images.dtype).view(1, 1, 3, 1, 1)
        patches = agg.patch_embed(((images - mean) / std).reshape(b * s, 3, h, w))  # [B*S, N, C]
        c = patches.shape[-1]
        patches = patches.reshape(b, s, -1, c)

        def special(token: Tensor, offset: Tensor) -> Tensor:  # [1, 2, X, C] -> [B, S+T, X, C]
            parts = [token[:, :1].expand(b, 1, -1, -1), token[:, 1:].expand(b, s - 1, -1, -1)]
            if t:
                parts.append((token[:, 1:] + offset).expand(b, t, -1, -1))
            return torch.cat(parts, dim=1)

        if t:
            ray_patches = self.nvs.ray_embed(rays.to(patches.dtype).reshape(b * t, 6, h, w))
            if reprojection is not None:
                ray_patches = ray_patches + self.nvs.reprojection_embed(
                    reprojection.to(patches.dtype).reshape(b * t, REPROJECTION_CHANNELS, h, w))
            patches = torch.cat((patches, ray_patches.flatten(2).transpose(1, 2).reshape(b, t, -1, c)), dim=1)
        tokens = torch.cat((special(agg.camera_token, self.nvs.camera_token).to(patches.dtype),
                            special(agg.register_token, self.nvs.register_token).to(patches.dtype),
                            patches), dim=2)                                  # [B, S+T, P, C]
        rope = agg._rope_tables(h // agg.patch_size, w // agg.patch_size, images.device)
        return agg.alternate(tokens, rope, keep, store_dtype)

    @staticmethod
    def _check_cameras(name: str, images: Tensor, cameras, count: int | None = None):
        if cameras is None:
            return None
        if not (isinstance(cameras, (tuple, list)) and len(cameras) == 2):
            raise ShapeError(f"{name} must be a pair (K [B, N, 3, 3], cam_from_world [B, N, 3, 4])")
        K, E = cameras
        if K.dim() == 3:
            K, E = K[None], E[None]
        b = images.shape[0]
        n = K.shape[1] if K.dim() == 4 else -1
        if tuple(K.shape) != (b, n, 3, 3) or tuple(E.shape) != (b, n, 3, 4) or (count is not None and n != count):
            want = "N" if count is None else str(count)
            raise ShapeError(f"{name} must be (K [B={b}, {want}, 3, 3], cam_from_world [B={b}, {want}, 3, 4]), "
                             f"got {list(K.shape)} and {list(E.shape)}")
        return K.float(), E.float()

    def _check_reprojection(self, images: Tensor, rays: Tensor, reprojection) -> dict | None:
        """The target_reprojection dict, checked, as float tensors with validity cleaned (finite depth > 0)."""
        if self.config.nvs_condition != "reprojection" or rays is None:
            return None
        b, t = rays.shape[:2]
        h, w = images.shape[-2:]
        if reprojection is None:  # nothing rendered: every pixel is one the geometry cannot show
            z = images.new_zeros(b, t, h, w)
            return {"rgb": images.new_zeros(b, t, 3, h, w), "depth": z, "valid": z.bool(), "confidence": z}
        if not isinstance(reprojection, dict) or not {"rgb", "depth", "valid"} <= set(reprojection):
            raise ShapeError("target_reprojection must be a dict with rgb [B, T, 3, H, W], depth [B, T, H, W], "
                             "valid [B, T, H, W] and optionally confidence [B, T, H, W] (distill.teacher.reproject"
                             "(...).model_input())")
        rgb, depth, valid = reprojection["rgb"], reprojection["depth"], reprojection["valid"]
        conf = reprojection.get("confidence")
        for name, x, shape in (("rgb", rgb, (b, t, 3, h, w)), ("depth", depth, (b, t, h, w)),
                               ("valid", valid, (b, t, h, w)), ("confidence", conf, (b, t, h, w))):
            if x is not None and tuple(x.shape) != shape:
                raise ShapeError(f"target_reprojection[{name!r}] must have shape {list(shape)}, got {list(x.shape)}")
        dev = images.device
        depth = depth.to(dev).float()
        valid = valid.to(dev).bool() & torch.isfinite(depth) & (depth > 0)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        conf = valid.float() if conf is None else torch.where(valid, torch.nan_to_num(conf.to(dev).float()), 0.0)
        rgb = torch.where(valid[:, :, None], torch.nan_to_num(rgb.to(dev).float()), 0.0)
        return {"rgb": rgb, "depth": depth, "valid": valid, "confidence": conf}

    @staticmethod
    def _reprojection_channels(rep: dict) -> Tensor:
        """[B, T, REPROJECTION_CHANNELS, H, W]: rgb normalised as the images are (0 off the valid pixels), depth in
        the geometry's scale, validity and confidence."""
        mean = torch.tensor(IMAGE_MEAN, device=rep["rgb"].device).view(1, 1, 3, 1, 1)
        std = torch.tensor(IMAGE_STD, device=rep["rgb"].device).view(1, 1, 3, 1, 1)
        v = rep["valid"].float()[:, :, None]
        return torch.cat(((rep["rgb"] - mean) / std * v, rep["depth"][:, :, None], v,
                          rep["confidence"][:, :, None]), dim=2)

    def _blend(self, out: dict, feats: Tensor, images: Tensor, target_cameras, source_cameras,
               rep: dict | None = None, given_depth: Tensor | None = None) -> None:
        """Blend the generated colour out["rgb"] with the source pixels the target depth points at: the
        reprojection's depth where it is valid, the model's own elsewhere."""
        h, w = images.shape[-2:]
        if source_cameras is None:
            E, K = decode_pose(out["pose_enc"].float(), (h, w))
        else:
            K, E = source_cameras
        tK, tE = target_cameras
        c = self.config
        depth, src_depth = out["target_depth"][..., 0].float(), out["depth"][..., 0].float()
        scale = None
        if rep is not None:
            scale = self._scale_from_reprojection(depth.detach(), rep)
        if c.nvs_warp_scale_span > 0 and (scale is None or not bool(torch.isfinite(scale).all())):
            searched = fit_depth_scale(images, K, E, tK, tE, depth.detach(), src_depth.detach(),
                                       span=c.nvs_warp_scale_span, tolerance=c.nvs_warp_tolerance)
            scale = searched if scale is None else torch.where(torch.isfinite(scale), scale, searched)
        if scale is not None:
            scale = torch.nan_to_num(scale, nan=1.0, posinf=1.0)
            depth, src_depth = depth * scale[:, None, None, None], src_depth * scale[:, None, None, None]
            out["warp_depth_scale"] = scale
        if given_depth is not None:  # the given geometry's source depth decides visibility where it has one
            given_depth = given_depth.to(src_depth.device).float()
            known = torch.isfinite(given_depth) & (given_depth > 0)
            src_depth = torch.where(known, given_depth, src_depth)
        extra = None
        if rep is not None:
            rv, rd = rep["valid"], rep["depth"]
            disagree = torch.tanh((rd - depth) / (c.nvs_warp_tolerance * rd.clamp_min(1e-6))) * rv
            extra = torch.stack((rv.float(), disagree), dim=2)              # [B, T, BLEND_EXTRA, H, W]
            depth = torch.where(rv, rd, depth)
        res = warp_sources(images, K, E, tK, tE, depth, src_depth, c.nvs_warp_tolerance)
        b, t, s = res.colour.shape[:3]
        x = res.features()                                                   # [B, T, S, FEATURES, H, W]
        f = feats[:, :, None].expand(-1, -1, s, -1, -1, -1)
        gen_in = feats
        if extra is not None:
            x = torch.cat((x, extra[:, :, None].expand(-1, -1, s, -1, -1, -1)), dim=3)
            gen_in = torch.cat((feats, extra), dim=2)
        src_logit = self.nvs.blend(torch.cat((f, x), dim=3).flatten(0, 2)).reshape(b, t, s, h, w)
        src_logit = src_logit.masked_fill(~res.usable, float("-inf"))
        gen_logit = self.nvs.blend_generated(gen_in.flatten(0, 1)).reshape(b, t, 1, h, w)
        logits, colours = [gen_logit, src_logit], [out["rgb"][:, :, None], res.colour]
        if extra is not None:  # the consensus of the sources that see the point, where the reprojection is valid
            _, mean, n = consensus(res)
            ok = rep["valid"] & (n >= 1)
            okf = ok[:, :, None].to(mean.dtype)
            c_in = torch.cat((feats, mean * okf, (n[:, :, None] / s) * okf, extra), dim=2)
            c_logit = self.nvs.blend_consensus(c_in.flatten(0, 1)).reshape(b, t, 1, h, w)
            logits.append(c_logit.masked_fill(~ok[:, :, None], float("-inf")))
            colours.append(mean[:, :, None])
        weights = torch.softmax(torch.cat(logits, dim=2), dim=2)           # generated is always finite
        colours = torch.cat(colours, dim=2)                                 # [B, T, 1 + S (+ 1), 3, H, W]
        out["rgb_generated"] = out["rgb"]
        out["rgb"] = (weights[:, :, :, None] * colours).sum(2)
        out["source_weight"] = 1.0 - weights[:, :, 0]

    def _scale_from_reprojection(self, depth: Tensor, rep: dict, min_share: float = 0.01) -> Tensor:
        """[B]: the median over the reprojection's valid pixels of its depth over the model's target depth, kept
        within exp(+-nvs_warp_scale_span) when the search is on; nan for a sample where under `min_share` of the
        pixels are valid (the caller then searches). This puts the model's own depth at the given geometry's
        scale wherever the reprojection cannot say the depth itself."""
        ok = rep["valid"] & torch.isfinite(depth) & (depth > 0)
        ratio = torch.where(ok, rep["depth"] / torch.where(ok, depth, torch.ones_like(depth)), torch.nan)
        med = ratio.flatten(1).nanmedian(dim=1).values
        enough = ok.flatten(1).float().mean(1) >= min_share
        span = self.config.nvs_warp_scale_span
        if span > 0:
            med = med.clamp(math.exp(-span), math.exp(span))
        return torch.where(enough, med, torch.full_like(med, float("nan")))

    def _check_rays(self, images: Tensor, rays: Tensor | None) -> Tensor | None:
        if rays is None:
            return None
        if rays.dim() == 4:
            rays = rays[None]
        b, _, _, h, w = images.shape
        if rays.dim() != 5 or rays.shape[0] != b or rays.shape[2] != 6 or rays.shape[3:] != (h, w):
            raise ShapeError(f"target_rays must have shape [B={b}, T, 6, H={h}, W={w}] (see model.nvs.target_rays), "
                             f"got {list(rays.shape)}")
        return rays if rays.shape[1] else None

    def forward(self, images: Tensor, target_rays: Tensor | None = None, query_points: Tensor | None = None,
                heads: Collection[str] | None = None, target_cameras: tuple[Tensor, Tensor] | None = None,
                source_cameras: tuple[Tensor, Tensor] | None = None, target_reprojection: dict | None = None,
                source_depth: Tensor | None = None) -> dict:
        """images [S, 3, H, W] or [B, S, 3, H, W] in [0, 1]; target_rays [B, T, 6, H, W] (see `target_rays`), or
        target_cameras = (K [B, T, 3, 3], cam_from_world [B, T, 3, 4]) relative to the first source camera at
        VGGT's scale, from which the rays are built (with `config.nvs_warp` the cameras are required);
        source_cameras = (K [B, S, 3, 3], cam_from_world [B, S, 3, 4]) in the same frame, for the warp only
        (None: the model's own predicted cameras); target_reprojection (config nvs_condition="reprojection"):
        what the geometry shows from each target camera, {"rgb" [B, T, 3, H, W], "depth" [B, T, H, W] (z in the
        cameras' frame and scale), "valid" [B, T, H, W] bool, "confidence" [B, T, H, W] in [0, 1] (optional)}, e.g.
        `distill.teacher.reproject(...).model_input()`; None means nothing is shown (all invalid). It enters the
        target frames' patch tokens beside the rays, and the warp takes its depth where it is valid;
        source_depth [B, S, H, W]: the given geometry's z-depth of the sources (same frame and scale as
        source_cameras), which the warp's visibility test uses where it is > 0 (the model's own elsewhere).

        Returns VGGT's outputs for the source frames (pose_enc [B, S, 9], pose_enc_list, depth [B, S, H, W, 1],
        depth_conf, world_points, world_points_conf, tracks with query_points) and, with targets,
        - rgb [B, T, 3, H, W] in (0, 1) (channels-first, as model tensors are),
        - target_depth [B, T, H, W, 1] and target_depth_conf [B, T, H, W] in the target cameras' frames,
        - with `config.nvs_warp`: rgb_generated [B, T, 3, H, W] (the generated colour alone), source_weight
          [B, T, H, W] (the share of rgb taken from the warped sources) and, with the scale search on,
          warp_depth_scale [B] (the factor applied to the predicted depths before warping).
        Differentiable with respect to images, target_rays and all trainable parameters. Heads run in fp32;
        on CUDA the aggregator runs in bf16 autocast, as VGGT.

        `heads` picks the outputs to compute, a subset of HEADS (None = all): training that only needs the
        generated views passes {"rgb", "depth"} and skips the camera and point heads' work.
        """
        heads = set(HEADS if heads is None else heads)
        if not heads <= set(HEADS):
            raise ValueError(f"heads={sorted(heads)}: choose from {HEADS}")
        images, query_points = self._check_inputs(images, query_points)
        c = self.config
        target_cameras = self._check_cameras("target_cameras", images, target_cameras)
        source_cameras = self._check_cameras("source_cameras", images, source_cameras, images.shape[1])
        if target_rays is None and target_cameras is not None:
            target_rays = plucker_rays(target_cameras[0], target_cameras[1], *images.shape[-2:])
        rays = self._check_rays(images, target_rays)
        want = [images.shape[0], images.shape[1], *images.shape[-2:]]
        if source_depth is not None and list(source_depth.shape) != want:
            raise ShapeError(f"source_depth must have shape [B, S, H, W] = {want}, got {list(source_depth.shape)}")
        rep = self._check_reprojection(images, rays, target_reprojection)
        rep_in = None if rep is None else self._reprojection_channels(rep)
        warp = c.nvs_warp and rays is not None and "rgb" in heads
        if warp:
            if target_cameras is None:
                raise ValueError("this VGGTNVS blends warped source pixels (config nvs_warp): pass "
                                 "target_cameras=(K, cam_from_world) instead of (or with) target_rays")
            if target_cameras[0].shape[1] != rays.shape[1]:
                raise ShapeError(f"target_cameras has {target_cameras[0].shape[1]} cameras, target_rays "
                                 f"{rays.shape[1]}")
            heads |= {"depth"} | (set() if source_cameras is not None else {"camera"})
        s = images.shape[1]
        keep = {c.depth - 1} | set(c.dpt_layers)
        if images.device.type == "cuda" and self.cuda_autocast:
            amp = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            with torch.autocast("cuda", dtype=amp):
                layers = self._aggregate(images, rays, keep, amp, rep_in)
        else:
            layers = self._aggregate(images, rays, keep, None, rep_in)
        start = self.aggregator.patch_start_idx
        src = [None if x is None else x[:, :s] for x in layers]
        out: dict = {}
        with torch.autocast(images.device.type, enabled=False):
            images32 = images.float()
            if self.camera_head is not None and "camera" in heads:
                out["pose_enc_list"] = self.camera_head(src[-1][:, :, :1].float(), c.camera_iterations)
                out["pose_enc"] = out["pose_enc_list"][-1]
            if self.point_head is not None and "point" in heads:
                out["world_points"], out["world_points_conf"] = self.point_head(src, images32, start)
            if self.track_head is not None and query_points is not None and "track" in heads:
                tracks, out["vis"], out["conf"] = self.track_head(src, images32, start, query_points)
                out["track"] = tracks[-1]
            if rays is None:
                if self.depth_head is not None and "depth" in heads:
                    out["depth"], out["depth_conf"] = self.depth_head(src, images32, start)
            else:
                tgt = [None if x is None else x[:, s:] for x in layers]
                # the dense heads read only the frames' shape from `images`
                frames = torch.cat((images32, images32.new_zeros(rays.shape[0], rays.shape[1], 3, *rays.shape[3:])),
                                   dim=1)
                if self.depth_head is not None and "depth" in heads:
                    depth, conf = self.depth_head(layers, frames, start)
                    out["depth"], out["depth_conf"] = depth[:, :s], conf[:, :s]
                    out["target_depth"], out["target_depth_conf"] = depth[:, s:], conf[:, s:]
                if "rgb" in heads:
                    feats = self.nvs.rgb_head(tgt, frames[:, s:], start)  # [B, T, F, H, W]
                    b, t = feats.shape[:2]
                    logits = self.nvs.rgb_out(feats.flatten(0, 1))
                    out["rgb"] = torch.sigmoid(logits).reshape(b, t, 3, *logits.shape[-2:])
                    if warp:
                        self._blend(out, feats, images32, target_cameras, source_cameras, rep, source_depth)
        if not self.training:
            out["images"] = images
        return out

