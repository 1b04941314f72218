"""'vggt_unlit': a Mitsuba integrator that shows each surface's emitted radiance, seen from either side.

Unlit meshes are area emitters whose radiance is their (linear) colour; this integrator returns that
radiance at the first hit, like prb with max_depth=1 but two-sided (Mitsuba's area emitter is one-sided).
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
