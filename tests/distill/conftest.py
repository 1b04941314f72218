"""Fixtures shared by the distill tests."""
import os
import subprocess

import pytest


@pytest.fixture
def tmpfs(tmp_path):
    """mount(name, *options): a real tmpfs at tmp_path / name (needs root; skipped otherwise)."""
    mounted = []

    def mount(name, *options, source=None):
        d = tmp_path / name
        if source is None:
            d.mkdir()
            cmd = ["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(d)]
        else:
            cmd = ["mount", "--bind", str(source), str(d)]
        if os.geteuid() != 0 or subprocess.run(cmd, capture_output=True).returncode != 0:
            pytest.skip("needs permission to mount a file system (root)")
        mounted.append(d)
        return d

    yield mount
    for d in reversed(mounted):
        subprocess.run(["umount", "-l", str(d)], capture_output=True)
