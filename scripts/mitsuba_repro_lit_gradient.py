"""Mitsuba 3 alone (no vggt-distill code): geometry gradients of a lit, welded real mesh against finite differences.

A welded scanned mesh (pymeshlab's sample bunny, decimated to 1500 faces), diffuse, 32x32, black background, a
rigid translation of every vertex (or --param rotation / displacement); loss = mean(w * image) with smooth
weights w. AD: mi.render + dr.backward with
prb_projective (max_depth 2), mean of --ad-seeds renders; FD: central differences of the same integrator's primal
at --fd-spp, steps h and 2h (same seed). Run with no arguments for the cases of docs/gradients.md:

  A. two point lights: AD 15-25 % off FD per axis (bias: the AD seeds agree within 2-5 %); Mitsuba warns that
     its indirect silhouette pass found no sample: a point light is never hit by a sampled direction, so the
     edge of its shadow is no boundary to the projective integrators;
  B. one point light at the camera (no shadow the camera can see): AD within noise of FD;
  C. a constant environment light: with sppi=0 AD matches FD (a rigid translation under a constant environment
     leaves every point's shadowing alone, so the indirect visibility term is 0); with the default sppi,
     Mitsuba's guided indirect term adds 2.3x the whole gradient;
  D. the bunny turning about its centre (--param rotation), two point lights: AD about 70 % off FD;
  E. the same with the light at the camera, where the translation (B) is within noise: about 40 % off; and with
     prb, which has no boundary term: the same AD as prb_projective;
  F. the bunny displaced along its normals by three smooth fields (--param displacement), light at the camera:
     about 14 % off;
  G, H. the bench's known primitive rows: the seamed UV sphere turning (about 60 %: a small gradient), the seamed
     torus translated (25 %) and turning (15 %), two point lights, max_depth 3.
Also --mesh cow / bone (pymeshlab's), sphere / torus (the bench's UV-seamed primitives, constant colour).

  python scripts/mitsuba_repro_lit_gradient.py              # the cases A-H (about 14 minutes on 2 cores)
  python scripts/mitsuba_repro_lit_gradient.py --case E     # one case
  python scripts/mitsuba_repro_lit_gradient.py --lights point --spp 256 --ad-seeds 8 --sppi 0
"""
import argparse, math, os, subprocess, sys, time
os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
import numpy as np
import drjit as dr
import mitsuba as mi

ap = argparse.ArgumentParser()
ap.add_argument("--mesh", default="bunny", choices=["bunny", "cow", "bone", "airplane", "blob", "sphere", "torus"])
ap.add_argument("--faces", type=int, default=1500)
ap.add_argument("--lights", default="point")  # point | cam | sphere | env | sphere+env | self (an emitting mesh)
ap.add_argument("--radius", type=float, default=0.05)
ap.add_argument("--integrator", default="prb_projective")
ap.add_argument("--max-depth", type=int, default=2)
ap.add_argument("--size", type=int, default=32)
ap.add_argument("--spp", type=int, default=64)
ap.add_argument("--spp-grad", type=int, default=0)
ap.add_argument("--fd-spp", type=int, default=1024)
ap.add_argument("--h", type=float, default=0.02)
ap.add_argument("--sppi", type=int, default=-1)
ap.add_argument("--sppp", type=int, default=-1)
ap.add_argument("--sppc", type=int, default=-1)
ap.add_argument("--seed-spp", type=int, default=0)
ap.add_argument("--guiding", default="")
ap.add_argument("--param", default="translation", choices=["translation", "rotation", "displacement"])
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--threads", type=int, default=1)
ap.add_argument("--facenormals", action="store_true")
ap.add_argument("--nofd", action="store_true")
ap.add_argument("--ad-seeds", type=int, default=1)
ap.add_argument("--fd-fixed-normals", action="store_true",
                help="finite differences with the vertex normals held at the unmoved mesh's")
CASES = [
    ("A: two point lights", ["--lights", "point", "--spp", "256", "--ad-seeds", "4", "--sppi", "0"]),
    ("B: one point light at the camera", ["--lights", "cam", "--spp", "256", "--ad-seeds", "4", "--sppi", "0"]),
    ("C: constant environment, sppi=0", ["--lights", "env", "--spp", "64", "--ad-seeds", "2", "--sppi", "0"]),
    ("C: constant environment, default sppi (= spp)", ["--lights", "env", "--spp", "64", "--ad-seeds", "2", "--nofd"]),
    ("D: rotation, two point lights", ["--param", "rotation", "--lights", "point", "--spp", "256", "--ad-seeds", "4",
                                        "--sppi", "0"]),
    ("E: rotation, one point light at the camera", ["--param", "rotation", "--lights", "cam", "--spp", "256",
                                                     "--ad-seeds", "2", "--sppi", "0"]),
    ("E: rotation, light at the camera, prb (no boundary term)", ["--param", "rotation", "--lights", "cam",
                                                                  "--integrator", "prb", "--spp", "256",
                                                                  "--ad-seeds", "2", "--nofd"]),
    ("F: displacement, one point light at the camera", ["--param", "displacement", "--lights", "cam", "--spp", "256",
                                                         "--ad-seeds", "2", "--sppi", "0"]),
    ("G: the seamed UV sphere turning, two point lights (bench: sphere prb_projective rotation)",
     ["--mesh", "sphere", "--param", "rotation", "--lights", "point", "--max-depth", "3", "--spp", "256",
      "--ad-seeds", "4", "--sppi", "0"]),
    ("H: the seamed torus translated, two point lights (bench: torus prb_projective translation)",
     ["--mesh", "torus", "--param", "translation", "--lights", "point", "--max-depth", "3", "--spp", "256",
      "--ad-seeds", "4", "--sppi", "0"]),
    ("H: the seamed torus turning, two point lights (bench: torus prb_projective rotation)",
     ["--mesh", "torus", "--param", "rotation", "--lights", "point", "--max-depth", "3", "--spp", "256",
      "--ad-seeds", "4", "--sppi", "0"]),
]
if len(sys.argv) == 1 or (len(sys.argv) == 3 and sys.argv[1] == "--case"):  # every case, or --case LETTER
    ran = False
    for title, extra in CASES:
        if len(sys.argv) == 3 and not title.startswith(sys.argv[2].upper() + ":"):
            continue
        ran = True
        print(f"== {title}", flush=True)
        subprocess.run([sys.executable, __file__, "--fd-spp", "4096", "--h", "0.01"] + extra, check=True)
    if not ran:
        sys.exit(f"--case {sys.argv[2]}: no such case; use one of {sorted({t[0] for t, _ in CASES})}")
    sys.exit(0)
a = ap.parse_args()
dr.set_thread_count(a.threads)
mi.set_variant("llvm_ad_rgb")

def seamed(name):
    """The bench's sphere and torus with their UV seams: latitude-longitude grids whose first and last columns
    (and the sphere's pole rows) are separate vertices at the same places; a constant colour (no texture)."""
    if name == "sphere":  # radius 0.8, 12 rings, 24 segments, z up
        th, ph = np.meshgrid(np.linspace(0, np.pi, 13), np.linspace(0, 2 * np.pi, 25), indexing="ij")
        v = 0.8 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
        rings, w, caps = 12, 25, True
    else:  # torus 0.6 / 0.25, 24 rings, 12 segments, tilted so that the hole shows
        U, V = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, 2 * np.pi, 13), indexing="ij")
        r = 0.6 + 0.25 * np.cos(V)
        v = np.stack([r * np.cos(U), r * np.sin(U), 0.25 * np.sin(V)], -1).reshape(-1, 3)
        v = v @ np.array([[1.0, 0.0, 0.0], [0.0, 0.8, -0.6], [0.0, 0.6, 0.8]]).T
        rings, w, caps = 24, 13, False
    f = []
    for i in range(rings):
        for j in range(w - 1):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            if caps:
                f += ([[a, c, b]] if i > 0 else []) + ([[b, c, d]] if i < rings - 1 else [])
            else:
                f += [[a, c, d], [a, d, b]]
    return v.astype(np.float32), np.array(f, dtype=np.uint32)


def load(name, faces):
    if name in ("sphere", "torus"):
        return seamed(name)
    import pymeshlab
    d = os.path.join(os.path.dirname(pymeshlab.__file__), "tests", "sample_meshes")
    ms = pymeshlab.MeshSet()
    if name == "blob":
        ms.create_sphere(subdiv=3)
    else:
        ms.load_new_mesh(os.path.join(d, {"bunny": "bunny.obj", "cow": "cow.obj", "bone": "bone.ply",
                                          "airplane": "airplane.obj"}[name]))
    ms.meshing_merge_close_vertices()
    if ms.current_mesh().face_number() > faces:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=faces, preservenormal=True)
    m = ms.current_mesh()
    v = m.vertex_matrix().astype(np.float64); f = m.face_matrix().astype(np.int64)
    if name == "blob":
        bump = 1 + 0.25 * np.sin(4 * v[:, 0]) * np.cos(3 * v[:, 1]) + 0.1 * v[:, 2]
        v = v * bump[:, None]
    if name in ("bunny", "cow"):   # y up -> z up
        v = v[:, [0, 2, 1]] * np.array([1, -1, 1])
    v -= (v.max(0) + v.min(0)) / 2
    v *= 0.8 / np.linalg.norm(v, axis=1).max()
    return v.astype(np.float32), f.astype(np.uint32)

v0, f = load(a.mesh, a.faces)
props = mi.Properties()
props["bsdf"] = mi.load_dict({"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.5, 0.4]}}})
if a.lights == "self":  # the mesh glows (area emitter, radiance 1) and nothing lights it: silhouettes only
    props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}})
mesh = mi.Mesh("m", len(v0), len(f), props, has_vertex_normals=not a.facenormals)
p = mi.traverse(mesh); p["vertex_positions"] = mi.Float(v0.ravel()); p["faces"] = mi.UInt32(f.ravel()); p.update()
if not a.facenormals:
    mesh.recompute_vertex_normals()
S = a.size
T = mi.ScalarTransform4f
scene_d = {"type": "scene", "m": mesh,
           "sensor": {"type": "perspective", "fov": math.degrees(2 * math.atan(0.5 / 1.1)), "fov_axis": "x",
                      "to_world": T().look_at(origin=[0.4, -3.0, 1.2], target=[0, 0, 0], up=[0, 0, 1]),
                      "film": {"type": "hdrfilm", "width": S, "height": S, "rfilter": {"type": "box"},
                               "sample_border": True, "pixel_format": "rgb"}}}
L = [((2.0, -3.0, 3.0), 20.0), ((-3.0, -1.0, 1.0), 8.0)]
if "cam" in a.lights:
    L = [((0.4, -3.0, 1.2), 30.0)]
for i, (pos, I) in enumerate(L):
    if "point" in a.lights or "cam" in a.lights:
        scene_d[f"l{i}"] = {"type": "point", "position": list(pos), "intensity": {"type": "rgb", "value": [I] * 3}}
    if "sphere" in a.lights:
        r = a.radius
        scene_d[f"l{i}"] = {"type": "sphere", "center": list(pos), "radius": r,
                            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [I / (math.pi * r * r)] * 3}}}
if "env" in a.lights:
    scene_d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.5] * 3}}
scene = mi.load_dict(scene_d)
params = mi.traverse(scene)
key = "m.vertex_positions"
base = mi.Float(params[key])
V0 = np.array(base).reshape(-1, 3)
integ = {"type": a.integrator, "max_depth": a.max_depth}
for k in ("sppi", "sppp", "sppc"):
    if getattr(a, k) >= 0: integ[k] = getattr(a, k)
if a.guiding: integ["guiding"] = a.guiding
integrator = mi.load_dict(integ)
if a.seed_spp: integrator.proj_seed_spp = a.seed_spp
rng = np.random.default_rng(1)
small = rng.random((3, 3, 3))
# smooth weights: bilinear upsample
ys = np.linspace(0, 2, S); i0 = np.minimum(ys.astype(int), 1); t = ys - i0
wy = small[i0] * (1 - t)[:, None, None] + small[i0 + 1] * t[:, None, None]
w = 0.5 + (wy[:, i0] * (1 - t)[None, :, None] + wy[:, i0 + 1] * t[None, :, None])
W = mi.TensorXf(w.astype(np.float32))
centre = V0.mean(0)
# displacement along the unperturbed vertex normals by three smooth fields, as distill bench fd's
N0 = np.array(params["m.vertex_normals"]).reshape(-1, 3) if not a.facenormals else np.zeros_like(V0)
ext = float((V0.max(0) - V0.min(0)).max())
X = (V0 - centre) / ext
FIELDS = np.stack([np.sin(3 * X[:, 0] + 1), np.cos(2 * X[:, 1]) * X[:, 2] * 2, np.ones(len(X))], 1)

def rot(pv):
    th = np.linalg.norm(pv)
    if th == 0: return np.eye(3)
    k = pv / th; K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K

def set_p(pv):
    if a.param == "translation":
        V = V0 + pv[None]
    elif a.param == "displacement":
        V = V0 + N0 * (FIELDS @ pv)[:, None]
    else:
        V = (V0 - centre) @ rot(pv).T + centre
    params[key] = mi.Float(V.astype(np.float32).ravel())
    params.update()
    if a.fd_fixed_normals:  # the FD with the normals of the unmoved mesh: what AD sees if it drops d(normal)
        params["m.vertex_normals"] = mi.Float(N0.astype(np.float32).ravel())
        params.update()

def primal(pv, spp, seed):
    set_p(pv)
    with dr.suspend_grad():
        img = mi.render(scene, params, integrator=integrator, spp=spp, seed=seed)
    return float(dr.mean(img * W, axis=None).array[0])

t0 = time.time()
# AD: translation t (3 vars) through positions
ads = []
for sd in range(a.ad_seeds):
    tv = mi.Vector3f(0.0)
    dr.enable_grad(tv)
    if a.param == "translation":
        pos = dr.unravel(mi.Point3f, base) + tv
    elif a.param == "displacement":
        amount = (mi.Float(FIELDS[:, 0].astype(np.float32)) * tv.x + mi.Float(FIELDS[:, 1].astype(np.float32)) * tv.y
                  + mi.Float(FIELDS[:, 2].astype(np.float32)) * tv.z)
        pos = dr.unravel(mi.Point3f, base) + mi.Vector3f(*[mi.Float(N0[:, k].astype(np.float32)) for k in range(3)]) * amount
    else:
        c = mi.Point3f(*[float(x) for x in centre])
        x = dr.unravel(mi.Point3f, base) - c
        pos = c + x + dr.cross(tv, x)
    params[key] = dr.ravel(pos)
    params.update()
    img = mi.render(scene, params, integrator=integrator, spp=a.spp, spp_grad=a.spp_grad or a.spp, seed=a.seed + sd, seed_grad=a.seed + sd + 100)
    loss = dr.mean(img * W, axis=None)
    dr.backward(loss)
    g = dr.grad(tv)
    ads.append([float(g.x[0]), float(g.y[0]), float(g.z[0])])
ads = np.array(ads)
ad = ads.mean(0)
if len(ads) > 1:
    print("ad se", ads.std(0, ddof=1) / np.sqrt(len(ads)))
tad = time.time() - t0
print(f"# {mi.__version__} {mi.variant()}, {a.mesh} {len(f)} faces, lights {a.lights}, {a.integrator} max_depth {a.max_depth}, "
      f"spp {a.spp} x {a.ad_seeds} seeds (AD), {a.fd_spp} (FD), sppi {a.sppi if a.sppi >= 0 else '= spp'}")
print(f"ad    {ad}  ({tad:.1f}s)")
if not a.nofd:
    for h in (a.h, 2 * a.h):
        fd = np.zeros(3)
        for k in range(3):
            e = np.zeros(3); e[k] = h
            fd[k] = (primal(e, a.fd_spp, 7) - primal(-e, a.fd_spp, 7)) / (2 * h)
        rel = np.linalg.norm(ad - fd) / np.linalg.norm(fd)
        cos = ad @ fd / np.linalg.norm(ad) / np.linalg.norm(fd)
        print(f"fd h={h:g} {fd}  rel {100*rel:.1f}%  cos {cos:.4f}  ({time.time()-t0:.1f}s)", flush=True)
