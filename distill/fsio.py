"""Writing outputs safely: atomic files and folders that honour the umask, the guard that decides which folder
`--overwrite` may replace, an advisory lock per output, and the clean-up of what a killed run left behind.

Temporary names are `.<name>.tmp-<random>` next to the output; a folder this tool wrote holds MARKER.
"""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from .errors import DistillError

MARKER = ".distill-output"


class OutputError(DistillError):
    """An output that must not be written: it is or holds an input, is not ours to replace, or is in use."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a plain `open(path, "w")` gives a new file under the current umask (0644 under 022)."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """The mode `mkdir` gives a new folder under the current umask (0755 under 022)."""
    return 0o777 & ~_umask()


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}.tmp-"


def atomic_write(path, data: bytes | Callable[[Path], None], *, overwrite: bool = True) -> Path:
    """Write `data` (bytes, or a function that writes a file at the path it is given) to a temporary file next to
    `path`, fsync it, give it the umask's mode and rename it into place. An existing `path` is an OutputError
    unless `overwrite`. Returns the path."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{p}: is a folder; choose a file name")
    if p.exists() and not overwrite:
        raise OutputError(f"{p}: exists; pass --overwrite to replace it or choose another output")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(p), dir=p.parent)
    try:
        if callable(data):
            os.close(fd)
            fd = -1
            data(Path(tmp))
            fd = os.open(tmp, os.O_RDONLY)
        else:
            with os.fdopen(os.dup(fd), "wb") as f:
                f.write(data)
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.chmod(tmp, file_mode())
        os.replace(tmp, p)
    except BaseException as exc:
        if fd >= 0:
            os.close(fd)
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and type(exc) is OSError and exc.errno:  # name the output, not the temporary
            raise OSError(exc.errno, exc.strerror, str(p)) from None
        raise
    return p


def atomic_text(path, text: str, *, overwrite: bool = True) -> Path:
    """atomic_write of UTF-8 text."""
    return atomic_write(path, text.encode(), overwrite=overwrite)


def is_ours(folder: Path) -> bool:
    """Whether `folder` was written by this tool: it holds MARKER (or, written before the marker existed, a
    dataset scene's transforms.json with our "vggt_distill" record, or a report's metrics.json + report.html)."""
    folder = Path(folder)
    if (folder / MARKER).is_file():
        return True
    tf = folder / "transforms.json"
    if tf.is_file() and tf.stat().st_size < 64 << 20:
        try:
            return '"vggt_distill"' in tf.read_text(errors="replace")
        except OSError:
            return False
    return (folder / "metrics.json").is_file() and (folder / "report.html").is_file()


def _within(a: Path, b: Path) -> bool:
    """a is b or inside b (both resolved)."""
    return a == b or b in a.parents


def check_output(out, inputs: Iterable = (), *, overwrite: bool = False, folder: bool = True,
                 what: str = "--out") -> Path:
    """Refuse an output before any work: an existing one without `overwrite`; with it, a folder this tool did not
    write (see is_ours), `/`, the home folder, the working folder or a parent of either; an output that is, holds
    or is inside one of `inputs`; a place that cannot be written. `folder`: the output replaces a whole folder
    (False: files are written into it, or `out` is one file). `what` names the setting in messages. Returns
    `out` resolved."""
    out = Path(out).expanduser()
    res = out.resolve()
    special = {Path("/"): "/", Path.home().resolve(): "the home folder", Path.cwd().resolve(): "the working folder"}
    for p, name in special.items():
        if p == res or res in p.parents:
            raise OutputError(f"{what} {out}: is {name if p == res else 'a parent of ' + name}; choose a new "
                              "folder such as out/run")
    for given in inputs:
        if given is None:
            continue
        inp = Path(given).expanduser().resolve()
        if _within(res, inp) or _within(inp, res):
            how = "is" if res == inp else "is inside" if _within(res, inp) else "holds"
            raise OutputError(f"{what} {out}: {how} the input {given}; write the output to a folder of its own")
    if folder and out.exists():
        if not out.is_dir():
            raise OutputError(f"{what} {out}: is a file; it must be a folder")
        if not overwrite:
            raise OutputError(f"{what} {out}: exists; pass --overwrite to replace it or choose another output")
        if not is_ours(out):
            raise OutputError(f"{what} {out}: exists and was not written by distill (no {MARKER}); --overwrite "
                              "replaces only distill's own outputs: move it away or choose another output")
    elif out.is_file() and not overwrite:
        raise OutputError(f"{what} {out}: exists; pass --overwrite to replace it or choose another output")
    check_writable(out, what)
    return res


def check_writable(out: Path, what: str = "--out") -> None:
    """Create and delete a probe file where `out` will be written (its nearest existing folder): a read-only file
    system, a missing permission or a full disk fails here, before the compute, with the OSError's own reason."""
    base = Path(out)
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise OutputError(f"{what} {out}: {base} is a file, not a folder; choose another output")
    try:
        with tempfile.NamedTemporaryFile(prefix=".distill-probe.tmp-", dir=base) as f:
            f.write(b"0")
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise OutputError(f"{what} {out}: cannot write in {base} ({os.strerror(exc.errno or 0)}); "
                          "choose a writable output") from None


def lock_path(out: Path) -> Path:
    """The lock file of output `out`: `.<name>.lock` next to it (outside it, so replacing the folder keeps it)."""
    out = Path(out)
    return out.parent / f".{out.name}.lock"


@contextmanager
def output_lock(out, what: str = "--out") -> Iterator[str | None]:
    """Hold an advisory lock (flock) on output `out` for the block: a second run into the same output is refused
    with one line. The kernel drops the lock when the holder dies, so a lock file left by a crash is taken over;
    yields a note naming the dead holder then (None otherwise). The lock file is removed on exit."""
    lp = lock_path(out)
    lp.parent.mkdir(parents=True, exist_ok=True)
    while True:  # the file may be unlinked by its last holder between our open and flock: lock the live one
        fd = os.open(lp, os.O_RDWR | os.O_CREAT, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise OutputError(f"{what} {out}: in use by a running distill (pid {holder}, lock {lp}); wait for it "
                              "to finish or choose another output") from None
        try:
            if os.fstat(fd).st_ino == os.stat(lp).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        old = os.pread(fd, 64, 0).decode(errors="replace").strip()
        note = f"a stale lock of pid {old} (no longer running) was taken over" if old else None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        try:
            yield note
        finally:
            os.ftruncate(fd, 0)
            Path(lp).unlink(missing_ok=True)
    finally:
        os.close(fd)


def clean_leftovers(folder, names: Sequence[str]) -> list[Path]:
    """Remove what a killed run left in `folder`: temporary files and folders `.<name>.*` of the given output
    names (`.<name>.tmp-*`, older `.<name>.XXXX` temporaries, `.<name>.old-*`). Call it holding the output's
    lock, so no live run's temporaries are touched. Returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    prefixes = tuple(f".{n}." for n in names)
    removed = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith(prefixes) and not p.name.endswith(".lock"):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def report_leftovers(removed: Sequence[Path], command: str) -> None:
    """One stderr line naming what clean_leftovers removed (nothing when nothing was)."""
    if removed:
        names = ", ".join(p.name for p in removed[:3]) + (f" and {len(removed) - 3} more" if len(removed) > 3 else "")
        print(f"{command}: removed {len(removed)} leftover(s) of an interrupted run: {names}", file=sys.stderr,
              flush=True)


@contextmanager
def atomic_folder(out) -> Iterator[Path]:
    """Yield a temporary folder next to `out`, given the umask's mode and MARKER; on success it replaces `out`
    (the old one removed after the rename), on failure it is removed. Leftovers of a killed earlier run into
    `out` are removed first (hold the output's lock around this)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_leftovers(out.parent, [out.name])
    tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(out), dir=out.parent))
    try:
        os.chmod(tmp, dir_mode())
        (tmp / MARKER).write_text("written by distill; `--overwrite` may replace this folder\n")
        yield tmp
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def regular_file(path, what: str = "input") -> Path:
    """`path` if it is a regular file (following links); a FIFO, device or socket would block or never end, so
    it is refused with one line, as is a missing file."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise DistillError(f"{p}: {what} does not exist") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode)
                else "a device or socket")
        raise DistillError(f"{p}: {what} is {kind}, not a regular file; pass a file")
    return p


@contextmanager
def guarded_output(out, inputs: Iterable = (), *, overwrite: bool = False, command: str = "distill",
                   folder: bool = True) -> Iterator[Path]:
    """check_output, then the output lock held for the block and check_output again (a run into `out` may have
    finished in between): what a command writing `out` runs first."""
    check_output(out, inputs, overwrite=overwrite, folder=folder)
    with output_lock(out) as note:
        if note:
            print(f"{command}: {note} ({lock_path(out)})", file=sys.stderr, flush=True)
        yield check_output(out, inputs, overwrite=overwrite, folder=folder)
