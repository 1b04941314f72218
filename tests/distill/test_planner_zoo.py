"""The effect planner on the zoo: the plan matches a full reference, and every kept effect earns its place."""
import pytest

from distill.bench.zoo import dropped
from distill.data.zoo import ZOO, zoo_scene
from renderers import MitsubaRenderer, RenderInputError, RenderPlan, plan
from renderers.planner import bias_rms as _bias_rms

SIZE, SPP = 40, 1024




def _pair(p: RenderPlan, scene, cam, spp=None):
    if p.backend == "mitsuba" and spp is not None:
        p = RenderPlan("mitsuba", p.integrator, p.max_depth, spp)
    return [p.render(scene, cam, seed=s).rgb for s in (11, 12)]


EXPECTED = {  # what each scene must get at least / at most
    "unlit": dict(backend="gl"),
    "convex_point": dict(backend="gl"),
    "occluders": dict(backend="mitsuba", shadows=True),
    "cornell": dict(backend="mitsuba", indirect=True),
    "glossy": dict(backend="mitsuba", specular=True),
    "glass": dict(backend="mitsuba", transmission=True, min_depth=4),
}


@pytest.mark.parametrize("name", ZOO)
def test_plan_is_right_and_every_kept_effect_counts(name):
    scene, cam = zoo_scene(name, SIZE)
    p = plan(scene, cam, noise_target=0.02)
    exp = EXPECTED[name]
    assert p.backend == exp["backend"], p.explain()
    for eff in ("shadows", "indirect", "specular", "transmission"):
        if exp.get(eff):
            assert p.effects[eff], p.explain()
    assert p.max_depth >= exp.get("min_depth", 0), p.explain()
    ref = [MitsubaRenderer(spp=2048, max_depth=12, integrator="path", seed=s).render(scene, cam).rgb for s in (1, 2)]
    tol = 0.25 * 0.02  # the planner's bias tolerance
    b_plan = _bias_rms(ref, _pair(p, scene, cam, SPP))
    assert b_plan <= 2 * tol, f"{name}: planned render off by {b_plan:.4f} rms\n{p.explain()}"
    d = dropped(p)
    if d is not None:
        b_drop = _bias_rms(ref, _pair(d, scene, cam, SPP))
        assert b_drop > max(1.5 * b_plan, 0.5 * tol), f"{name}: dropping ({d.reasons[0]}) costs nothing: " \
            f"{b_drop:.4f} vs {b_plan:.4f}"


def test_structural_rules():
    scene, cam = zoo_scene("occluders", 16)
    assert plan(scene, cam, outputs=("depth", "mask")).backend == "gl"
    g = plan(scene, cam, grads=("vertices",), probe_size=16, probe_spp=16)
    assert g.backend == "mitsuba" and g.integrator.endswith("_projective")
    t = plan(scene, cam, grads=("texture",), probe_size=16, probe_spp=16)
    assert t.integrator == "prb"
    f = plan(scene, cam, effects="full")
    assert f.integrator == "path" and f.max_depth == 12 and all(f.effects.values())
    assert "simulated" in f.explain()
    with pytest.raises(RenderInputError, match="outputs"):
        plan(scene, cam, outputs=("albedo",))
    with pytest.raises(RenderInputError, match="grads"):
        plan(scene, cam, grads=("roughness",))
