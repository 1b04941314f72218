"""The process's thread policy: torch (OpenMP), Dr.Jit and llvmpipe take turns on the cores without spin-waiting.

torch's OpenMP workers spin for a while after every parallel op by default (libgomp's wait policy), and while
they spin llvmpipe's rasteriser threads, Dr.Jit's workers and other processes wait for a core: GL renders and
Mitsuba renders were several times slower, and varied with the load. The policy, set as environment variables
that each library reads once when it starts:

- OMP_WAIT_POLICY=PASSIVE: OpenMP workers (torch, and MKL inside it) sleep as soon as their work is done;
- OMP_NUM_THREADS=<cores>: torch's intra-op threads (torch's own default on most machines);
- LP_NUM_THREADS=<cores>: llvmpipe's rasteriser threads (Mesa reads it when the GL context is created);
- Dr.Jit has no variable and starts one worker per core, which is the policy; MitsubaRenderer(threads=n) or
  `drjit.set_thread_count` changes it at any time.

<cores> is the number of cores this process may run on (its CPU affinity). `import renderers` (and so
`import distill`, the `distill` command and the test suite) applies it. A variable the caller set is never
changed, so the caller's environment overrides each setting; DISTILL_THREAD_POLICY=off leaves all of them alone.
Libraries read these once: when torch (libgomp) or a GL context started before `renderers` was imported, the
policy comes too late for them and `apply` warns once. In a notebook or script, import renderers (or distill)
before torch, or export OMP_WAIT_POLICY=PASSIVE before starting Python.
"""
from __future__ import annotations

import os
import sys
import warnings

SWITCH = "DISTILL_THREAD_POLICY"
VARIABLES = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "LP_NUM_THREADS")
# variable -> the shared libraries (names as in /proc/self/maps) that read it when they start
_READ_BY = {"OMP_WAIT_POLICY": ("libgomp",), "OMP_NUM_THREADS": ("libgomp",),
            "LP_NUM_THREADS": ("swrast_dri", "libgallium")}

_applied: dict[str, str] | None = None
_warned = False


class ThreadPolicyWarning(RuntimeWarning):
    """The thread policy could not reach a library that had already started."""


def available_cores() -> int:
    """Cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def policy_env(cores: int | None = None) -> dict[str, str]:
    """The policy's variables for `cores` (default: available_cores())."""
    n = str(cores or available_cores())
    return {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": n, "LP_NUM_THREADS": n}


def _loaded_libraries() -> str:
    try:
        with open("/proc/self/maps") as f:
            return f.read()
    except OSError:  # pragma: no cover - not Linux: judge by the Python modules instead
        return "libgomp" if "torch" in sys.modules else ""


def apply() -> dict[str, str]:
    """Set each policy variable the caller left unset; returns those set (the first call's, on later calls).

    Warns once (ThreadPolicyWarning) when a variable it set was already read by a library that started earlier.
    """
    global _applied, _warned
    if _applied is not None:
        return _applied
    if os.environ.get(SWITCH, "").strip().lower() in ("off", "0", "false", "no"):
        _applied = {}
        return _applied
    _applied = {k: v for k, v in policy_env().items() if k not in os.environ}
    os.environ.update(_applied)
    maps = _loaded_libraries() if _applied else ""
    late = [k for k in _applied if any(lib in maps for lib in _READ_BY[k])]
    if late and not _warned:
        _warned = True
        warnings.warn(f"thread policy: {', '.join(late)} set after the libraries that read them had started "
                      f"(torch or a GL context came before `import renderers`), so they keep spin-waiting threads; "
                      f"import renderers or distill before torch, or export OMP_WAIT_POLICY=PASSIVE before "
                      f"starting Python", ThreadPolicyWarning, stacklevel=3)
    return _applied


def settings() -> dict[str, str]:
    """What the process runs with now, for benchmark headers: each variable (or 'unset'), torch's and Dr.Jit's
    thread counts where those libraries are loaded, and whether the policy set anything."""
    out = {k: os.environ.get(k, "unset") for k in VARIABLES}
    if "torch" in sys.modules:
        out["torch threads"] = str(sys.modules["torch"].get_num_threads())
    if "drjit" in sys.modules:
        out["drjit threads"] = str(sys.modules["drjit"].thread_count())
    out["policy"] = ("off" if os.environ.get(SWITCH, "").strip().lower() in ("off", "0", "false", "no")
                     else f"set {','.join(_applied)}" if _applied else "caller's environment")
    return out


def describe() -> str:
    """settings() as one line."""
    return ", ".join(f"{k}={v}" for k, v in settings().items())
