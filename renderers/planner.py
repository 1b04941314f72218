"""The effect planner: the cheapest simulation that is still right for this scene and this request.

`plan(scene, camera, outputs=("rgb",), grads=())` walks a ladder of renderers from cheap to expensive:

  GL raster (unlit / Lambert without shadows)  <  Mitsuba `direct` (shadows, area and environment light,
  one specular bounce)  <  Mitsuba `path` with max_depth 3, 4, ... (indirect light, specular chains, glass)

and keeps the first rung whose probe render agrees with a full path-traced probe (max_depth 12) within a
bias tolerance tied to the noise target. Probes are tiny (the camera scaled to `probe_size` pixels) and
seeded, so a plan is reproducible. AOV-only requests go to GL; geometry gradients force a projective
integrator (prb returns zero geometry gradients); appearance gradients use prb. spp comes from the noise
measured on the chosen rung: noise std falls as 1/sqrt(spp).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Sequence

import torch

from .camera import Camera
from .color import linear_to_srgb, srgb_to_linear
from .errors import RenderInputError
from .scene import Scene

FULL_DEPTH = 12
GL_SUPERSAMPLE = 5  # GL plans antialias (5 x 5 box filter) like Mitsuba's film
AOVS = ("depth", "normal", "mask")
GRADS = ("vertices", "texture", "vertex_colors")


@dataclass(frozen=True)
class RenderPlan:
    """What to simulate. backend 'gl' or 'mitsuba'; integrator a Mitsuba integrator name (None for GL);
    effects: which light-transport effects are simulated; reasons: one line per decision."""

    backend: Literal["gl", "mitsuba"]
    integrator: str | None
    max_depth: int
    spp: int
    effects: dict = field(default_factory=dict)
    reasons: tuple[str, ...] = ()
    probe: dict = field(default_factory=dict)

    def explain(self) -> str:
        head = (f"plan: {self.backend}" + (f" / {self.integrator}, max_depth={self.max_depth}, spp={self.spp}"
                                             if self.backend == "mitsuba" else " raster"))
        on = [k for k, v in self.effects.items() if v]
        off = [k for k, v in self.effects.items() if not v]
        lines = [head, f"  simulated: {', '.join(on) or 'none'}; skipped: {', '.join(off) or 'none'}"]
        lines += [f"  - {r}" for r in self.reasons]
        return "\n".join(lines)

    def renderer(self, seed: int = 0, **kwargs):
        """A renderer configured by this plan."""
        if self.backend == "gl":
            from .gl import GLRenderer
            return GLRenderer(supersample=kwargs.pop("supersample", GL_SUPERSAMPLE), **kwargs)
        from .mitsuba_backend import MitsubaRenderer
        return MitsubaRenderer(spp=self.spp, max_depth=self.max_depth, integrator=self.integrator, seed=seed, **kwargs)

    def render(self, scene: Scene, camera: Camera, seed: int = 0):
        return self.renderer(seed).render(scene, camera)


def _probe_camera(camera: Camera, size: int) -> Camera:
    cam = camera[0] if len(camera) > 1 else camera
    s = min(1.0, size / max(cam.width, cam.height))
    w, h = max(4, round(cam.width * s)), max(4, round(cam.height * s))
    sx, sy = w / cam.width, h / cam.height
    K = cam.K[0].detach().clone()
    K[0, 0] *= sx; K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1] *= sx; K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5  # keep square pixels: fy scales with x
    return Camera(K, cam.cam_from_world[0].detach(), w, h)


def _mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b) ** 2).mean())


def _materials(scene: Scene) -> set[str]:
    return {m.material.kind for m in scene.meshes if m.num_faces}


def plan(scene: Scene, camera: Camera | None = None, outputs: Sequence[str] = ("rgb",),
         grads: Iterable[str] = (), noise_target: float = 0.01, effects: Literal["auto", "full"] = "auto",
         probe_size: int = 40, probe_spp: int = 128, max_spp: int = 4096, seed: int = 0) -> RenderPlan:
    """Choose backend, integrator, max_depth and spp for rendering `outputs` of `scene` from `camera`.

    outputs: any of 'rgb', 'depth', 'normal', 'mask'. grads: any of 'vertices', 'texture', 'vertex_colors'.
    noise_target: wanted per-pixel noise std of rgb (sRGB units); bias tolerated: a quarter of it (rms).
    effects='full' forces path tracing with every effect at max_depth 12. Without a camera the plan uses
    the scene's materials and lights only (no probes) and stays conservative.
    """
    outputs, grads = tuple(outputs), tuple(grads)
    for o in outputs:
        if o not in ("rgb",) + AOVS:
            raise RenderInputError(f"outputs: unknown {o!r}; choose from rgb, depth, normal, mask")
    for g in grads:
        if g not in GRADS:
            raise RenderInputError(f"grads: unknown {g!r}; choose from {', '.join(GRADS)}")
    if effects not in ("auto", "full"):
        raise RenderInputError(f"effects: expected 'auto' or 'full', got {effects!r}")
    kinds = _materials(scene)
    lights = {l.kind for l in scene.lights}
    specular = bool(kinds & {"rough_conductor"})
    transmission = "rough_dielectric" in kinds
    eff = {"shading": False, "shadows": False, "indirect": False, "specular": specular, "transmission": transmission}
    reasons: list[str] = []

    if effects == "full":
        integ = "prb_projective" if "vertices" in grads else "prb" if grads else "path"
        return RenderPlan("mitsuba", integ, FULL_DEPTH, _spp_default(noise_target), dict.fromkeys(eff, True),
                          ("effects='full': every effect forced",))
    if "rgb" not in outputs:
        if grads:
            raise RenderInputError("grads: gradients flow only through rgb here; add 'rgb' to outputs")
        return RenderPlan("gl", None, 0, 1, eff, ("AOV-only request (depth/normal/mask): exact in one raster pass",))
    if kinds <= {"unlit"} and not grads:
        return RenderPlan("gl", None, 0, 1, eff, ("every material is unlit: colours shown as is, no light transport",))
    if kinds <= {"unlit", "emitter"} and not grads and not (kinds & {"emitter"} and lights):
        return RenderPlan("gl", None, 0, 1, eff, ("only unlit and emissive surfaces: no light transport",))
    eff["shading"] = True

    if camera is None:  # no probes possible: decide from materials and lights only
        depth = FULL_DEPTH if transmission else (6 if specular else 4)
        eff.update(shadows=True, indirect=True)
        reasons.append("no camera given: no probe renders, conservative path tracing")
        return _finish(eff, reasons, depth, grads, _spp_default(noise_target), {})

    from .gl import GLRenderer
    from .mitsuba_backend import MitsubaRenderer

    pcam = _probe_camera(camera, probe_size)
    tol = (0.25 * noise_target) ** 2

    def mi(depth, integ, s, spp=probe_spp):
        return MitsubaRenderer(spp=spp, max_depth=depth, integrator=integ, seed=s).render(scene, pcam).rgb

    # Bias of a rung against the full probe, at two seeds (see bias_rms).
    seeds = (seed, seed + 1)
    full = [mi(FULL_DEPTH, "path", s) for s in seeds]
    noise_full = _mse(full[0], full[1]) / 2
    probe = {"probe_size": [pcam.width, pcam.height], "probe_spp": probe_spp, "noise_full_std": math.sqrt(noise_full)}

    def bias2(cands) -> float:
        return bias_rms(full, cands) ** 2

    gl_ok = lights <= {"point", "directional", "environment"} and kinds <= {"diffuse", "unlit", "emitter"} \
        and not grads
    if gl_ok:
        img = GLRenderer(supersample=GL_SUPERSAMPLE).render(scene, pcam).rgb
        b2 = bias2([img, img])
        probe["gl_bias_rms"] = math.sqrt(b2)
        if b2 <= tol:
            reasons.append(f"GL Lambert matches the full probe (bias rms {math.sqrt(b2):.4f} <= "
                           f"{math.sqrt(tol):.4f}): no visible shadows or interreflection")
            return RenderPlan("gl", None, 0, 1, eff, tuple(reasons), probe)
        reasons.append(f"shadows/interreflection visible: GL Lambert is off by {math.sqrt(b2):.4f} rms")
    else:
        why = "area lights" if "area" in lights else "glossy or glass materials" if kinds - {"diffuse", "unlit", "emitter"} \
            else "gradients requested"
        reasons.append(f"GL raster ruled out: {why}")

    chosen, chosen_noise = FULL_DEPTH, noise_full
    for depth in range(2, FULL_DEPTH):
        integ = "direct" if depth == 2 else "path"
        cands = [mi(depth, integ, s) for s in seeds]
        b2 = bias2(cands)
        probe[f"bias_rms_depth{depth}"] = math.sqrt(b2)
        if b2 <= tol:
            chosen, chosen_noise = depth, _mse(cands[0], cands[1]) / 2
            break
        reasons.append(f"max_depth {depth} misses light: bias rms {math.sqrt(b2):.4f} > {math.sqrt(tol):.4f}")
    eff["shadows"] = True
    eff["indirect"] = chosen >= 3
    eff["specular"] = specular and chosen >= 2
    if chosen == 2:
        reasons.append("direct light with shadows suffices: the next bounce adds less than the tolerance")
    else:
        reasons.append(f"max_depth {chosen}: deeper bounces add less than the tolerance")
    if not specular:
        reasons.append("no glossy materials: no specular paths")
    if not transmission:
        reasons.append("no glass: no transmission paths")
    # noise std scales as 1/sqrt(spp): spp = probe_spp * (sigma_probe / target)^2
    sigma = math.sqrt(max(chosen_noise, 1e-12))
    spp = min(max_spp, max(1, 2 ** math.ceil(math.log2(max(1.0, probe_spp * (sigma / noise_target) ** 2)))))
    reasons.append(f"spp {spp}: probe noise {sigma:.4f} at {probe_spp} spp, target {noise_target}")
    probe["noise_std_chosen"] = sigma
    return _finish(eff, reasons, chosen, grads, spp, probe)


def bias_rms(ref_pair: Sequence[torch.Tensor], cand_pair: Sequence[torch.Tensor]) -> float:
    """RMS bias (sRGB units) of a candidate render against a reference, free of the noise of either.

    ref_pair, cand_pair: two renders each [..., 3] sRGB, at two independent seeds (a candidate without noise,
    such as GL, may be passed twice). With D_k = ref_k - cand_k, E[D_1 * D_2] = bias^2 per pixel because the
    two pairs' noise is independent. Differences are taken in linear light, where pixel means are unbiased
    (sRGB-encoding a noisy mean biases it: Jensen), and mapped to sRGB units by the slope of the sRGB curve
    at the reference's value.
    """
    r0, r1, c0, c1 = (srgb_to_linear(x) for x in (*ref_pair, *cand_pair))
    rbar, cbar = 0.5 * (r0 + r1), 0.5 * (c0 + c1)
    level = rbar.clamp(0.0031308, 1.0)
    tangent = 1.055 / 2.4 * level ** (1 / 2.4 - 1)  # d sRGB / d linear at the reference
    gap = rbar - cbar
    secant = (linear_to_srgb(rbar) - linear_to_srgb(cbar)) / torch.where(gap.abs() > 1e-4, gap, torch.ones_like(gap))
    slope = torch.where(gap.abs() > 1e-4, secant, tangent)
    b2 = ((r0 - c0) * (r1 - c1) * slope ** 2).mean()
    return math.sqrt(max(0.0, float(b2)))


def _finish(eff, reasons, depth, grads, spp, probe) -> RenderPlan:
    if "vertices" in grads:
        integ = "direct_projective" if depth <= 2 else "prb_projective"
        reasons.append("geometry gradients requested: projective integrator (prb gives none)")
    elif grads:
        integ = "prb"
        reasons.append("appearance gradients only: prb")
    else:
        integ = "direct" if depth <= 2 else "path"
    return RenderPlan("mitsuba", integ, depth, spp, eff, tuple(reasons), probe)


def _spp_default(noise_target: float) -> int:
    # rule of thumb for diffuse scenes when nothing is measured: per-sample std ~ 0.3 in sRGB
    return min(4096, 2 ** math.ceil(math.log2(max(1.0, (0.3 / noise_target) ** 2))))
