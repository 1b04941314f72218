"""The thread policy (renderers.threads) reaches torch's OpenMP runtime from a clean environment, leaves the
caller's own settings alone, and warns once when it comes too late. Each case is a fresh interpreter."""
import os
import subprocess
import sys
from pathlib import Path

from renderers import threads

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str, **env) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in threads.VARIABLES and k != threads.SWITCH}
    base["PYTHONPATH"] = str(ROOT)
    base.update(env)
    return subprocess.run([sys.executable, "-W", "always", "-c", code], env=base, cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_policy_reaches_libgomp_from_a_clean_environment():
    """`import distill` before torch: libgomp itself reports the passive wait policy and the thread count
    (OMP_DISPLAY_ENV prints what the runtime read), and llvmpipe's count is in the environment."""
    r = _python("import os, distill, torch; torch.ones(1 << 16).sum(); print(os.environ['LP_NUM_THREADS'])",
                OMP_DISPLAY_ENV="TRUE")
    assert r.returncode == 0, r.stderr
    n = threads.available_cores()
    assert "OMP_WAIT_POLICY = 'PASSIVE'" in r.stderr and f"OMP_NUM_THREADS = '{n}'" in r.stderr
    assert r.stdout.split() == [str(n)] and "ThreadPolicyWarning" not in r.stderr


def test_callers_settings_win_and_the_switch_turns_it_off():
    code = "import os, renderers; print(*(os.environ.get(k, '-') for k in renderers.threads.VARIABLES))"
    r = _python(code, OMP_WAIT_POLICY="ACTIVE", LP_NUM_THREADS="1")
    assert r.stdout.split() == ["ACTIVE", str(threads.available_cores()), "1"], r.stderr
    r = _python(code, **{threads.SWITCH: "off"})
    assert r.stdout.split() == ["-", "-", "-"], r.stderr


def test_too_late_warns_once():
    """torch first: the policy cannot reach libgomp any more, and says so once however often it is applied."""
    r = _python("import torch, renderers; renderers.threads.apply(); import distill; renderers.threads.apply()")
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("ThreadPolicyWarning") == 1 and "OMP_WAIT_POLICY" in r.stderr
    assert "import renderers or distill before torch" in r.stderr
