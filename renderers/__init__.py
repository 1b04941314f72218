"""Cameras, scenes, and two renderers behind one `render(scene, camera)` interface: ModernGL (fast) and Mitsuba 3 (differentiable)."""
from . import threads

threads.apply()  # before anything below starts torch (renderers/threads.py)

from .camera import Camera, look_at_matrix  # noqa: E402
from .errors import RenderInputError
from .result import RenderResult
from .scene import Light, Material, Mesh, Scene


def __getattr__(name):  # backends import their heavy libraries on first use
    if name == "GLRenderer":
        from .gl import GLRenderer
        return GLRenderer
    if name == "MitsubaRenderer":
        from .mitsuba_backend import MitsubaRenderer
        return MitsubaRenderer
    if name in ("plan", "RenderPlan"):
        from . import planner
        return getattr(planner, name)
    raise AttributeError(name)


__all__ = ["Camera", "Mesh", "Material", "Light", "Scene", "RenderResult", "RenderInputError",
           "GLRenderer", "MitsubaRenderer", "plan", "RenderPlan", "look_at_matrix"]
