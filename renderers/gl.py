"""ModernGL rasteriser on headless EGL (Mesa llvmpipe on the CPU, the GPU's driver when present): rgb, z-depth,
normals and mask for a Scene seen by a Camera. No gradients: the teacher signal needs none (see DESIGN.md).

Conventions (../shared/CONVENTIONS.md), as implemented here:
- Projection: a camera-space point (X, Y, Z) (OpenCV) goes to clip space with
  x_c = (2 fx / W) X + (2 s / W) Y + ((2 cx + 1) / W - 1) Z,   y_c = (2 fy / H) Y + ((2 cy + 1) / H - 1) Z,
  w_c = Z, and z_c mapping [near, far] to [-1, 1]. So GL's window x is u + 0.5 and window y is v + 0.5: the
  centre of GL pixel (col i, row j) is the OpenCV pixel centre (u, v) = (i, j), the same ray as pixel_rays().
- y: GL's window y runs along OpenCV's v (down), so framebuffer row 0 is the image's top row and the read-back
  needs no flip; this mirrors the window, so `front_face` is 'cw' to keep gl_FrontFacing = "seen from outside".
- near / far: by default per camera from the scene's vertices in camera space: far = 1.01 * max z,
  near = max(0.99 * min z, 1e-4 * far) (geometry closer than that is clipped). Pass `near` / `far` to fix them.
  The 24-bit depth buffer only resolves visibility; `depth` is the fragment's camera-space z in an R32F target.
- Textures: rows uploaded in image order, so texture row 0 is v = 0 (v down, glTF); bilinear, no mipmaps,
  wrap = clamp to edge. Textures, vertex colours and Material.color are decoded sRGB -> linear before filtering
  and interpolation and the result encoded back to sRGB (as Mitsuba, glTF and GL's sRGB textures do), so at texel
  centres and for constant colours "unlit" shows the stored values; between them the blend is in linear light.
"""
from __future__ import annotations

import ctypes
import os
from collections import OrderedDict
import moderngl
import numpy as np
import torch

from . import _clip
from ._gl_shaders import CAMERA_FS, CAMERA_VS, MAX_LIGHTS, UV_FS, UV_VS
from .camera import Camera
from .color import linear_to_srgb, srgb_to_linear
from .errors import RenderInputError
from .result import RenderResult
from .scene import Mesh, Scene

_SHADING = {"unlit": 0, "diffuse": 1, "rough_conductor": 1, "rough_dielectric": 1, "emitter": 2}
_ALBEDO = {"texture": 0, "vertex_colors": 1, "constant": 2}
_FBO_CACHE_SIZE = 4


class _GL:
    """The process's one context, its programs, and framebuffers cached by size (oldest released first)."""

    def __init__(self):
        self.pid = os.getpid()
        self.ctx = moderngl.create_context(standalone=True, backend="egl", libgl="libGL.so.1",
                                           libegl="libEGL.so.1")
        self.camera_prog = self.ctx.program(vertex_shader=CAMERA_VS, fragment_shader=CAMERA_FS)
        self.uv_prog = self.ctx.program(vertex_shader=UV_VS, fragment_shader=UV_FS)
        self.max_size = int(self.ctx.info["GL_MAX_TEXTURE_SIZE"])
        self._fbos: OrderedDict[tuple, tuple] = OrderedDict()

    def framebuffer(self, kind: str, width: int, height: int) -> moderngl.Framebuffer:
        key = (kind, width, height)
        if key in self._fbos:
            self._fbos.move_to_end(key)
            return self._fbos[key][0]
        size = (width, height)
        if kind == "camera":  # rgb+mask, z-depth, normal; 24-bit depth buffer for the depth test only
            colors = [self.ctx.texture(size, 4, dtype="f4"), self.ctx.texture(size, 1, dtype="f4"),
                      self.ctx.texture(size, 4, dtype="f4")]
            depth = self.ctx.depth_renderbuffer(size)
        else:  # uv: position+mask, normal
            colors = [self.ctx.texture(size, 4, dtype="f4"), self.ctx.texture(size, 4, dtype="f4")]
            depth = None
        fbo = self.ctx.framebuffer(color_attachments=colors, depth_attachment=depth)
        self._fbos[key] = (fbo, *colors, *([depth] if depth is not None else []))
        while len(self._fbos) > _FBO_CACHE_SIZE:
            _, objs = self._fbos.popitem(last=False)
            for o in objs:
                o.release()
        return fbo


_STATE: _GL | None = None


def gl_state() -> _GL:
    """The process's GL state, created on first use (and again in a forked child, which cannot share it)."""
    global _STATE
    if _STATE is None or _STATE.pid != os.getpid():
        _STATE = _GL()
    return _STATE


def count_live_gl_objects() -> dict[str, int]:
    """Live GL names per kind in the renderers' context, asked of the driver (glIs*), for leak tests.

    Scans names up to the highest one handed out so far, found by creating and releasing one object of each kind.
    """
    st = gl_state()
    with st.ctx:
        return _count_live(st)


def _count_live(st: _GL) -> dict[str, int]:
    ctx = st.ctx
    lib = ctypes.CDLL("libGL.so.1")
    probes = {"buffer": ctx.buffer(b"\0" * 4), "texture": ctx.texture((1, 1), 1),
              "renderbuffer": ctx.renderbuffer((1, 1))}
    probes["framebuffer"] = ctx.framebuffer([probes["renderbuffer"]])
    probes["vertex_array"] = ctx.vertex_array(st.uv_prog, [])
    tops = {k: o.glo for k, o in probes.items()}
    for k in ("vertex_array", "framebuffer", "renderbuffer", "texture", "buffer"):
        probes[k].release()
    names = {"buffer": "glIsBuffer", "texture": "glIsTexture", "renderbuffer": "glIsRenderbuffer",
             "framebuffer": "glIsFramebuffer", "vertex_array": "glIsVertexArray"}
    counts = {}
    for kind, fn_name in names.items():
        fn = getattr(lib, fn_name)
        fn.restype = ctypes.c_ubyte
        fn.argtypes = [ctypes.c_uint]
        counts[kind] = sum(bool(fn(i)) for i in range(1, tops[kind] + 1))
    return counts


def projection_matrix(K: torch.Tensor, width: int, height: int, near: float, far: float) -> torch.Tensor:
    """clip_from_cam [4, 4] (float64) for one K [3, 3]: OpenCV pixel centres land on GL pixel centres (module doc)."""
    K = K.double()
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    P = torch.zeros(4, 4, dtype=torch.float64)
    P[0, 0], P[0, 1], P[0, 2] = 2 * fx / width, 2 * s / width, (2 * cx + 1) / width - 1
    P[1, 1], P[1, 2] = 2 * fy / height, (2 * cy + 1) / height - 1
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _mat_bytes(m: torch.Tensor) -> bytes:  # column-major float32, as GLSL expects
    return np.ascontiguousarray(m.double().numpy().T, dtype=np.float32).tobytes()


class _MeshOnGL:
    """One mesh's GL buffers and texture for one render call; released by `release`."""

    def __init__(self, st: _GL, mesh: Mesh, prog: moderngl.Program, with_texture: bool = True):
        if with_texture and mesh.texture is not None and max(mesh.texture.shape[:2]) > st.max_size:
            h, w = mesh.texture.shape[:2]
            raise RenderInputError(f"{mesh.name}.texture: {h}x{w} exceeds this GL's limit of {st.max_size} "
                                   f"texels a side; downsample the texture")
        V = mesh.vertices.shape[0]
        verts = mesh.vertices.detach().cpu().float()                          # [V, 3]
        normals = mesh.vertex_normals().detach().cpu().float()                 # [V, 3]
        uv = mesh.uv.detach().cpu().float() if mesh.uv is not None else torch.zeros(V, 2)
        colors = (srgb_to_linear(mesh.vertex_colors.detach().cpu().float()) if mesh.vertex_colors is not None
                  else torch.zeros(V, 3))                                       # [V, 3] linear
        data = torch.cat([verts, normals, uv, colors], dim=1).numpy().astype(np.float32)  # [V, 11]
        self.objects = []
        self.vbo = st.ctx.buffer(np.ascontiguousarray(data).tobytes())
        self.objects.append(self.vbo)
        self.ibo = st.ctx.buffer(mesh.faces.detach().cpu().numpy().astype(np.int32).tobytes())
        self.objects.append(self.ibo)
        # attributes a program lacks (the UV pass has no colour) become padding
        layout = (("in_pos", 3), ("in_normal", 3), ("in_uv", 2), ("in_color", 3))
        fmt = " ".join(f"{n}f" if name in prog else f"{4 * n}x" for name, n in layout)
        names = [name for name, _ in layout if name in prog]
        self.vao = st.ctx.vertex_array(prog, [(self.vbo, fmt, *names)], index_buffer=self.ibo, index_element_size=4)
        self.objects.insert(0, self.vao)
        self.texture = None
        if mesh.texture is not None and with_texture:
            tex = srgb_to_linear(mesh.texture.detach().cpu().float()).contiguous()  # [h, w, 3] linear, row 0 = v 0
            h, w = tex.shape[:2]
            self.texture = st.ctx.texture((w, h), 3, tex.numpy().tobytes(), dtype="f4", alignment=1)
            self.texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.texture.repeat_x = self.texture.repeat_y = False  # clamp to edge, as the Mitsuba backend
            self.objects.append(self.texture)

    def release(self):
        for o in self.objects:
            o.release()
        self.objects = []


class GLRenderer:
    """Rasterises a Scene with ModernGL. Not differentiable: outputs are detached float32 tensors.

    Shading (linear light, no shadows, no inter-reflection): `Material.unlit()` shows the texture (bilinear),
    else vertex colours, else `Material.color` (blended in linear light, see the module docstring); `emitter`
    shows color * intensity (linear). Every other material (rough_conductor and rough_dielectric included: GL
    serves teacher reprojection and AOVs, Mitsuba is the physics) is Lambert:
    L = albedo / pi * sum_i E_i max(0, n . l_i) + albedo * L_env, with point lights E = intensity / d^2,
    directional lights E = irradiance, area lights approximated as a one-sided point light at their centre
    (E = radiance * area * max(0, cos at the light) / d^2), the environment unoccluded.
    Where nothing is hit rgb is Scene.background, or the environment's radiance when the scene has one.
    Area lights themselves are not drawn (nor in depth / mask), as in the Mitsuba backend's AOVs.
    Normals are interpolated area-weighted vertex normals (Mesh.vertex_normals(): faces with their own vertices
    get flat normals), flipped toward the camera on back faces (no face is culled); `normal` holds the flipped one.

    near, far: clipping distances along z; None picks them per camera from the scene (see the module docstring).
    supersample: odd s >= 1. rgb becomes the mean, in linear light, of s x s samples spread evenly over each pixel
    (a box filter, as Mitsuba's film with rfilter=box); depth, mask and normal stay those of the centre sample,
    which is the pixel centre itself.
    One GL context per process, shared by all instances; not thread-safe.
    """

    def __init__(self, near: float | None = None, far: float | None = None, supersample: int = 1):
        if not (isinstance(supersample, int) and supersample >= 1 and supersample % 2 == 1):
            raise RenderInputError(f"supersample: expected an odd positive int (1, 3, 5, ...), got {supersample!r}")
        if near is not None and near <= 0:
            raise RenderInputError(f"near: expected a positive distance, got {near}")
        if near is not None and far is not None and far <= near:
            raise RenderInputError(f"far: expected far > near, got near={near}, far={far}")
        self.near, self.far, self.supersample = near, far, supersample

    # ------------------------------------------------------------------ camera pass
    def render(self, scene: Scene, camera: Camera) -> RenderResult:
        """rgb [N, H, W, 3], depth [N, H, W], mask [N, H, W], normal [N, H, W, 3]; no leading N for one camera.

        Tensors are on the camera's device, float32 (mask bool), detached: nothing here is differentiable.
        """
        if not isinstance(scene, Scene):
            raise RenderInputError(f"scene: expected renderers.Scene, got {type(scene).__name__}")
        if not isinstance(camera, Camera):
            raise RenderInputError(f"camera: expected renderers.Camera, got {type(camera).__name__}")
        lights = [lt for lt in scene.lights if lt.kind != "environment"]
        if len(lights) > MAX_LIGHTS:
            raise RenderInputError(f"scene.lights: GLRenderer shades at most {MAX_LIGHTS} point, directional or "
                                   f"area lights, got {len(lights)}; merge or drop some")
        ss = self.supersample
        W, H = camera.width * ss, camera.height * ss
        st = gl_state()
        if max(W, H) > st.max_size:
            raise RenderInputError(f"camera: {W}x{H} (x{ss} supersampling) exceeds this GL's limit of "
                                   f"{st.max_size} pixels a side")
        if ss > 1:  # sub-pixel (k, l) of pixel (u, v) is OpenCV pixel (s u + k, s v + l) of a camera s times finer
            K = camera.K.detach().cpu().clone()
            K[:, :2] *= ss
            K[:, :2, 2] += (ss - 1) / 2
            camera_hi = Camera(K, camera.cam_from_world.detach().cpu(), W, H)
        else:
            camera_hi = camera
        with torch.no_grad(), st.ctx:  # make our context current, whatever else the process has made current
            meshes = [m for m in scene.meshes if m.num_faces > 0]
            prog = st.camera_prog
            self._set_lights(prog, scene)
            fbo = st.framebuffer("camera", W, H)
            uploaded = []
            try:
                for m in meshes:
                    uploaded.append(_MeshOnGL(st, m, prog))
                outs = [self._render_one(st, fbo, scene, meshes, uploaded, camera_hi, i) for i in range(len(camera))]
            finally:
                for u in uploaded:
                    u.release()
        rgb, depth, mask, normal = (torch.stack(t) for t in zip(*outs))
        if ss > 1:
            n, c = len(camera), ss // 2
            lin = srgb_to_linear(rgb).reshape(n, camera.height, ss, camera.width, ss, 3).mean((2, 4))
            rgb = linear_to_srgb(lin)
            depth, mask, normal = depth[:, c::ss, c::ss], mask[:, c::ss, c::ss], normal[:, c::ss, c::ss]
        res = RenderResult(rgb.contiguous(), depth.contiguous(), mask.contiguous(), normal.contiguous())
        if not camera.batched:
            res = res[0]
        dev = camera.K.device
        return RenderResult(*(t.to(dev) for t in (res.rgb, res.depth, res.mask, res.normal)))

    def _near_far(self, scene: Scene, cam_from_world: torch.Tensor) -> tuple[float, float] | None:
        return _clip.near_far(scene, cam_from_world, self.near, self.far)

    def _render_one(self, st, fbo, scene, meshes, uploaded, camera, i):
        W, H = camera.width, camera.height
        ctx = st.ctx
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        nf = self._near_far(scene, camera.cam_from_world[i])
        if nf is not None:
            E = torch.eye(4, dtype=torch.float64)
            E[:3] = camera.cam_from_world[i].detach().cpu().double()
            prog = st.camera_prog
            prog["cam_from_world"].write(_mat_bytes(E))
            prog["clip_from_cam"].write(_mat_bytes(projection_matrix(camera.K[i].detach().cpu(), W, H, *nf)))
            ctx.enable_only(moderngl.DEPTH_TEST)
            ctx.depth_func = "<"
            ctx.front_face = "cw"
            for mesh, up in zip(meshes, uploaded):
                mat = mesh.material
                prog["shading"].value = _SHADING[mat.kind]
                prog["albedo_source"].value = _ALBEDO[mesh.albedo_source()]
                prog["base_color"].value = tuple(srgb_to_linear(torch.tensor(mat.color)).tolist())
                prog["emit_intensity"].value = float(mat.intensity)
                if up.texture is not None:
                    up.texture.use(0)
                    prog["tex"].value = 0
                up.vao.render(moderngl.TRIANGLES)
        rgba = _read(fbo, 0, 4, H, W)                                           # [H, W, 4]
        depth = _read(fbo, 1, 1, H, W)[..., 0]                                  # [H, W]
        normal = _read(fbo, 2, 4, H, W)[..., :3]                                # [H, W, 3]
        mask = rgba[..., 3] > 0.5
        bg = _background(scene)
        rgb = torch.where(mask[..., None], rgba[..., :3], bg)
        depth = torch.where(mask, depth, torch.zeros(()))
        normal = torch.where(mask[..., None], normal, torch.zeros(()))
        return rgb.contiguous(), depth.contiguous(), mask, normal.contiguous()

    @staticmethod
    def _set_lights(prog, scene: Scene):
        pos = np.zeros((MAX_LIGHTS, 4), np.float32)
        dirs = np.zeros((MAX_LIGHTS, 4), np.float32)
        val = np.zeros((MAX_LIGHTS, 4), np.float32)
        env = np.zeros(3, np.float64)
        n = 0
        for lt in scene.lights:
            if lt.kind == "environment":
                env += lt.value
                continue
            kind = {"directional": 0.0, "point": 1.0, "area": 2.0}[lt.kind]
            area = lt.size[0] * lt.size[1] if lt.kind == "area" else 0.0
            pos[n] = (*lt.position, kind)
            dirs[n] = (*lt.direction, area)
            val[n, :3] = lt.value
            n += 1
        prog["n_lights"].value = n
        for name, arr in (("light_pos", pos), ("light_dir", dirs), ("light_val", val)):
            if name in prog:
                prog[name].write(arr.tobytes())
        prog["env_radiance"].value = tuple(env.tolist())

    # ------------------------------------------------------------------ UV pass
    @classmethod
    def rasterize_uv(cls, mesh: Mesh, size) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rasterise `mesh` in UV space for texture baking. size: int or (h, w) texels.

        Returns position [h, w, 3] (world surface point at each texel centre), normal [h, w, 3] (interpolated
        vertex normal, unit), mask [h, w] bool. Texel (row r, col c) has its centre at uv ((c + 0.5) / w,
        (r + 0.5) / h), v down from the first row as in CONVENTIONS.md. A texel is covered when its centre lies
        inside a UV triangle; where UV triangles overlap the last drawn wins. Not differentiable.
        """
        if not isinstance(mesh, Mesh):
            raise RenderInputError(f"mesh: expected renderers.Mesh, got {type(mesh).__name__}")
        h, w = _texel_size(size)
        st = gl_state()
        if max(h, w) > st.max_size:
            raise RenderInputError(f"size: {h}x{w} exceeds this GL's limit of {st.max_size} texels a side")
        if mesh.uv is None:
            raise RenderInputError(f"{mesh.name}.uv: rasterize_uv needs per-vertex uv; pass uv=[V, 2]")
        with torch.no_grad(), st.ctx:
            fbo = st.framebuffer("uv", w, h)
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            if mesh.num_faces > 0:
                up = _MeshOnGL(st, mesh, st.uv_prog, with_texture=False)
                try:
                    st.ctx.enable_only(moderngl.NOTHING)
                    up.vao.render(moderngl.TRIANGLES)
                finally:
                    up.release()
            pos = _read(fbo, 0, 4, h, w)                                        # [h, w, 4]
            normal = _read(fbo, 1, 4, h, w)[..., :3]                            # [h, w, 3]
        mask = pos[..., 3] > 0.5
        return pos[..., :3].contiguous(), normal.contiguous(), mask


def _background(scene: Scene) -> torch.Tensor:
    """sRGB [3] where nothing is hit: the environment's radiance when there is one (as Mitsuba shows it),
    else Scene.background."""
    env = [lt.value for lt in scene.lights if lt.kind == "environment"]
    if env:
        return linear_to_srgb(torch.tensor(env, dtype=torch.float32).sum(0))
    return torch.tensor(scene.background, dtype=torch.float32).clamp(0, 1)


def _texel_size(size) -> tuple[int, int]:
    hw = (size, size) if isinstance(size, int) else tuple(size) if isinstance(size, (tuple, list)) else ()
    if len(hw) != 2 or not all(isinstance(x, int) and x >= 1 for x in hw):
        raise RenderInputError(f"size: expected a positive int or (h, w) positive ints, got {size!r}")
    return hw


def _read(fbo: moderngl.Framebuffer, attachment: int, components: int, h: int, w: int) -> torch.Tensor:
    """Attachment as [h, w, components] float32; row 0 is GL's window row 0, which is image row 0 here."""
    raw = fbo.read(components=components, attachment=attachment, dtype="f4", alignment=1)
    return torch.from_numpy(np.frombuffer(raw, dtype=np.float32).copy()).reshape(h, w, components)


__all__ = ["GLRenderer", "projection_matrix", "count_live_gl_objects", "gl_state"]
