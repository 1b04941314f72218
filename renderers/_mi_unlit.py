"""'vggt_unlit': a Mitsuba integrator that shows each surface's emitted radiance, seen from either side.

Unlit meshes are area emitters whose radiance is their (linear) colour; this integrator returns that
radiance at the first hit, like prb with max_depth=1 but two-sided (Mitsuba's area emitter is one-sided),
and like a rasteriser it casts one ray through each pixel centre (no jitter, no anti-aliasing), so it is
exact and noise-free and agrees with GLRenderer's unlit pixel for pixel.
Differentiable (radiative backpropagation) w.r.t. emitter textures and vertex colours, and w.r.t.
vertex positions through the hit point's uv / barycentrics only: no visibility (silhouette) gradients.
"""
from __future__ import annotations

NAME = "vggt_unlit"
_registered: set[str] = set()


def register() -> None:
    """Register for the active variant (plugins are per variant)."""
    import drjit as dr
    import mitsuba as mi
    if mi.variant() in _registered:
        return
    from mitsuba.ad.integrators.common import RBIntegrator

    class UnlitIntegrator(RBIntegrator):
        def sample_rays(self, scene, sensor, sampler):
            """Every sample of pixel (i, j) is the ray through film position (i + 0.5, j + 0.5)."""
            film = sensor.film()
            size = film.crop_size()
            idx = dr.arange(mi.UInt32, dr.prod(size) * sampler.sample_count())
            idx //= dr.opaque(mi.UInt32, sampler.sample_count())
            pos = mi.Vector2i()
            pos.y = mi.Int32(idx // size[0])
            pos.x = mi.Int32(idx) - pos.y * int(size[0])
            pos_film = (mi.Vector2f(pos) + 0.5) / mi.ScalarVector2f(size)
            with dr.resume_grad():
                ray, weight = sensor.sample_ray_differential(
                    time=sensor.shutter_open(), sample1=0.0, sample2=pos_film, sample3=mi.Vector2f(0.5))
            return ray, weight, mi.Vector2f(pos + mi.Vector2i(film.crop_offset()))

        def sample(self, mode, scene, sampler, ray, δL, state_in, active, **kwargs):
            primal = mode == dr.ADMode.Primal
            with dr.resume_grad(when=not primal):
                si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
                si.wi = mi.Vector3f(si.wi.x, si.wi.y, dr.abs(si.wi.z))  # emit from both sides
                L = si.emitter(scene).eval(si, active)
            if not primal:
                with dr.resume_grad():
                    if mode == dr.ADMode.Backward:
                        dr.backward_from(δL * L)
                    else:
                        δL = dr.forward_to(L)
            return (L if primal else δL), si.is_valid(), [], L

    mi.register_integrator(NAME, lambda props: UnlitIntegrator(props))
    _registered.add(mi.variant())
