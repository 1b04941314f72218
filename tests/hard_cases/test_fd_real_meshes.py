"""MitsubaRenderer geometry gradients against finite differences on real meshes (issue 15): a welded blob, a UV
sphere (seam and poles) and a torus (two seams), unlit (direct_projective) and lit (prb_projective), rigid
translation, rotation and per-vertex displacement. The rows are distill.bench.fd's (`distill bench fd` prints
the whole table); the FD reference is taken at two step sizes that must agree first. Three seam rows that
were far off run here (32 x 32, 64 / 1024 spp, fixed seeds; about 45 s on 2 cores); the welded blob's rows and the
known rows (fd.KNOWN) only in the bench. Rows go into the gradient-check table (conftest)."""
import pytest

from distill.bench import fd

from .conftest import record_grad

ROWS = [("sphere", "direct_projective", "translation"), ("torus", "direct_projective", "translation"),
        ("sphere", "prb_projective", "displacement")]  # 134 %, 96 %, 33 % off before issue 15


@pytest.mark.parametrize("mesh,integrator,param", ROWS)
def test_geometry_gradient_matches_finite_differences(mesh, integrator, param):
    """AD within 10 % of central differences and cosine >= 0.99; the two FD steps agree within 5 %."""
    r = fd.fd_row(mesh, integrator, param)
    record_grad(f"mitsuba {mesh} {param}", "geometry (real mesh)", f"{integrator}, FD h and 2h", r.rel,
                fd.THRESHOLD["geometry"], f"cos {r.cos:.4f}, fd(h) vs fd(2h) {r.fd_agree:.3f}")
    assert r.fd_agree <= 0.5 * fd.THRESHOLD["geometry"], f"FD steps disagree ({r.fd_agree:.3f}): no reference"
    assert r.rel <= fd.THRESHOLD["geometry"], fd.format_row(r)
    assert r.cos >= fd.THRESHOLD["cosine"], fd.format_row(r)


def test_unknown_mesh_or_parameter_is_a_named_error():
    from distill.errors import DistillError
    with pytest.raises(DistillError, match="mesh: unknown 'cube'"):
        fd.mesh_geometry("cube")
    v, f, _, _ = fd.mesh_geometry("sphere")
    with pytest.raises(DistillError, match="param: unknown 'scale'"):
        fd.deformation("scale", v, f)
