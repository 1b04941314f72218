"""Hard-case stress matrix (issue 8): shared helpers, small sizes, two CPU threads, and the gradient-check table.

Every test states in its docstring what the case does: every output and gradient finite, or a refusal with a
ValueError subclass whose message names the input.
"""
from __future__ import annotations

import re

import pytest
import torch

torch.set_num_threads(2)

GRAD_TABLE: list[dict] = []  # rows appended by test_gradcheck / test_mitsuba_fd, printed at the end of the run


def record_grad(function: str, kind: str, method: str, rel_err: float, threshold: float, note: str = "") -> None:
    """One row of the gradient-check table (shown in pytest's terminal summary)."""
    GRAD_TABLE.append(dict(function=function, kind=kind, method=method, rel_err=rel_err, threshold=threshold,
                           note=note))


def pytest_terminal_summary(terminalreporter):
    if not GRAD_TABLE:
        return
    tr = terminalreporter
    tr.section("gradient checks (tests/hard_cases)")
    tr.write_line(f"{'function':44s} {'kind':18s} {'method':34s} {'rel err':>9s} {'thresh':>7s}  note")
    for r in GRAD_TABLE:
        tr.write_line(f"{r['function']:44s} {r['kind']:18s} {r['method']:34s} {r['rel_err']:9.2e} "
                      f"{r['threshold']:7.2g}  {r['note']}")


def assert_finite(*tensors, names=None) -> None:
    """Every tensor (or None) is all finite."""
    for i, t in enumerate(tensors):
        if t is None:
            continue
        t = torch.as_tensor(t)
        if t.is_floating_point():
            bad = int((~torch.isfinite(t)).sum())
            assert bad == 0, f"{names[i] if names else i}: {bad} non-finite values"


def assert_refused(exc_info, *words) -> None:
    """The refusal (an exception or pytest's ExceptionInfo) is a ValueError subclass and its message names the input (any of `words`)."""
    err = exc_info if isinstance(exc_info, BaseException) else exc_info.value
    assert isinstance(err, ValueError), f"{type(err).__name__} is not a ValueError subclass"
    msg = str(err)
    assert any(re.search(re.escape(w), msg, re.IGNORECASE) for w in words), f"message names none of {words}: {msg}"


@pytest.fixture(scope="session")
def tiny_vggt():
    torch.manual_seed(0)
    from model import VGGT
    return VGGT.from_config("tiny", enable_track=False).eval()


@pytest.fixture(scope="session")
def gl_ok():
    """Skip GL tests where no EGL context can be made."""
    try:
        from renderers.gl import gl_state
        gl_state()
    except Exception as exc:  # pragma: no cover - depends on the machine
        pytest.skip(f"no GL context: {exc}")
    return True
