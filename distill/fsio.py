"""Writing outputs safely: atomic files and folders that honour the umask, the guard that decides which folder
`--overwrite` may replace, an advisory lock per output, and the clean-up of what a killed run left behind.

Only MARKER makes a folder this tool's own. Temporaries next to an output are named `.<name>.distill-tmp-<pid>-<token>`
(a folder being replaced: `.<name>.distill-old-<pid>-<token>`): a pattern only this tool makes, so that the sweep of
what a killed run left removes those of a dead pid and nothing else. Locks are `.<name>.lock` holding
"distill <pid>".
"""
from __future__ import annotations

import errno
import fcntl
import os
import re
import secrets
import shlex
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


def tmp_prefix(path) -> str:
    """The prefix of this process's temporaries for `path` (mkstemp / mkdtemp add the token)."""
    return f".{Path(path).name}.distill-tmp-{os.getpid()}-"


# what tmp_prefix + mkstemp's token, or atomic_folder's replaced folder, look like: nothing else is swept
_LEFTOVER = re.compile(r"\.(?P<name>.+)\.distill-(?:tmp|old)-(?P<pid>[1-9][0-9]*)-[a-z0-9_]+")


def _running(pid: int) -> bool:
    """Whether process `pid` exists; one of another user counts (it may still be writing its temporaries)."""
    if pid == os.getpid():
        return True
    if pid > 2**31 - 1:  # beyond any pid_max
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix(p), dir=p.parent)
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
    """Whether `folder` was written by this tool: it holds MARKER as a regular file (not a link). Nothing else
    counts, not even files distill writes (metrics.json, a transforms.json with its record): a user's folder may
    hold those too, and `--overwrite` would delete the rest."""
    try:
        return stat.S_ISREG(os.lstat(Path(folder) / MARKER).st_mode)
    except OSError:
        return False


def not_ours(out: Path, what: str = "") -> OutputError:
    """The refusal of an existing `out` that is not ours (see is_ours), with how to remove it by hand."""
    return OutputError(f"{what} {out}: ".lstrip() + f"exists and was not written by distill (no {MARKER}; "
                       "outputs of a distill before it have none either); --overwrite replaces only distill's own: "
                       "if it is an old output you no longer need, remove it by hand (rm -r "
                       f"{shlex.quote(str(out))}), or choose another output")


def _within(a: Path, b: Path) -> bool:
    """a is b or inside b (both resolved)."""
    return a == b or b in a.parents


def check_output(out, inputs: Iterable = (), *, overwrite: bool = False, folder: bool = True,
                 what: str = "--out") -> Path:
    """Refuse an output before any work: an existing one without `overwrite`; with it, a folder this tool did not
    write (see is_ours); a folder output that is a link; `/`, the home folder, the working folder or a parent of
    either; an output that is, holds or is inside one of `inputs`; a place that cannot be written. `folder`: the
    output replaces a whole folder (False: files are written into it, or `out` is one file). `what` names the
    setting in messages. Returns `out` resolved."""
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
    if folder and out.is_symlink():  # replacing it would replace the link, not what it points at
        raise OutputError(f"{what} {out}: is a symbolic link (to {os.readlink(out)}); pass the folder itself or "
                          "choose another output")
    if folder and out.exists():
        if not out.is_dir():
            raise OutputError(f"{what} {out}: is a file; it must be a folder")
        if not overwrite:
            raise OutputError(f"{what} {out}: exists; pass --overwrite to replace it or choose another output")
        if not is_ours(out):
            raise not_ours(out, what)
    elif os.path.lexists(out) and not out.is_dir() and not overwrite:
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
        with tempfile.NamedTemporaryFile(prefix=tmp_prefix("distill-probe"), dir=base) as f:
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


_LOCK_TEXT = re.compile(rb"(?:distill )?([1-9][0-9]{0,9})\n?")  # ours; a bare pid: an older distill's
_LOCK_MAX = 32


def _lock_fd(lp: Path, what: str, out) -> int:
    """Open lock file `lp`, created if missing, refusing what this tool would not have made: a link (O_NOFOLLOW),
    anything but a regular file, a file with other names (a hard link)."""
    def refuse(how: str) -> OutputError:
        return OutputError(f"{what} {out}: its lock file {lp} is {how}, not one distill made; remove it if it is "
                           f"not yours (rm {shlex.quote(str(lp))}) or choose another output")

    try:
        st = os.lstat(lp)
    except FileNotFoundError:
        st = None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise refuse(f"a symbolic link (to {os.readlink(lp)})")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise refuse("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO, device or socket")
    try:
        fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, file_mode())
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # made a link since the lstat
            raise refuse("a symbolic link") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
        os.close(fd)
        raise refuse("a hard link to another file" if stat.S_ISREG(st.st_mode) else "not a regular file")
    return fd


def _lock_holder(fd: int) -> tuple[str | None, bool]:
    """(the pid a lock file names, whether its content is a distill lock's): empty is one (made, not yet written,
    or emptied at exit)."""
    text = os.pread(fd, _LOCK_MAX + 1, 0)
    if not text:
        return None, True
    m = _LOCK_TEXT.fullmatch(text)
    return (m.group(1).decode(), True) if m else (None, False)


@contextmanager
def output_lock(out, what: str = "--out") -> Iterator[str | None]:
    """Hold an advisory lock (flock) on output `out` for the block: a second run into the same output is refused
    with one line. The kernel drops the lock when the holder dies, so a lock file left by a crash is taken over;
    yields a note naming the dead holder then (None otherwise). The lock file holds "distill <pid>" and is removed
    on exit. A lock path that is a link, not a regular file, or holds what distill does not write is refused and
    left as it is: it may be the user's."""
    lp = lock_path(out)
    lp.parent.mkdir(parents=True, exist_ok=True)
    while True:  # the file may be unlinked by its last holder between our open and flock: lock the live one
        fd = _lock_fd(lp, what, out)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _lock_holder(fd)[0] or "unknown"
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise OutputError(f"{what} {out}: in use by a running distill (pid {holder}, lock {lp}); wait for it "
                              "to finish or choose another output") from None
        try:
            if os.fstat(fd).st_ino == os.lstat(lp).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        old, ours = _lock_holder(fd)
        if not ours:
            raise OutputError(f"{what} {out}: its lock file {lp} holds something distill does not write; remove it "
                              f"if it is not yours (rm {shlex.quote(str(lp))}) or choose another output")
        note = f"a stale lock of pid {old} (no longer running) was taken over" if old else None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"distill {os.getpid()}\n".encode(), 0)
        try:
            yield note
        finally:
            os.ftruncate(fd, 0)
            Path(lp).unlink(missing_ok=True)
    finally:
        os.close(fd)


def clean_leftovers(folder, names: Sequence[str]) -> list[Path]:
    """Remove what a killed run left in `folder` for the given output names: temporaries `.<name>.distill-tmp-
    <pid>-<token>` and replaced folders `.<name>.distill-old-<pid>-<token>` whose process `pid` is no longer
    running. Nothing else is touched: not a user's `.<name>.local`, not a link, not a live run's temporary (call it
    holding the output's lock all the same). Returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    wanted = set(names)
    removed = []
    for p in sorted(folder.iterdir()):
        m = _LEFTOVER.fullmatch(p.name)
        if not m or m.group("name") not in wanted or _running(int(m.group("pid"))):
            continue
        mode = os.lstat(p).st_mode
        if stat.S_ISDIR(mode):
            shutil.rmtree(p, ignore_errors=True)
        elif stat.S_ISREG(mode):
            p.unlink(missing_ok=True)
        else:  # a link, a FIFO, ...: nothing this tool makes
            continue
        removed.append(p)
    return removed


def report_leftovers(removed: Sequence[Path], command: str) -> None:
    """One stderr line naming each path clean_leftovers removed (nothing when nothing was)."""
    if removed:
        print(f"{command}: removed {len(removed)} leftover(s) of an interrupted run: "
              f"{', '.join(str(p) for p in removed)}", file=sys.stderr, flush=True)


@contextmanager
def atomic_folder(out, command: str = "distill") -> Iterator[Path]:
    """Yield a temporary folder next to `out`, given the umask's mode and MARKER; on success it replaces `out`
    (the old one renamed to a `.distill-old-` name, then removed), on failure it is removed. Leftovers of a killed
    earlier run into `out` are removed first and named on stderr under `command` (hold the output's lock around
    this). An `out` that is a link is refused: the rename would replace the link, not the folder."""
    out = Path(out)
    if out.is_symlink():
        raise OutputError(f"{out}: is a symbolic link (to {os.readlink(out)}); write to the folder itself or choose "
                          "another output")
    out.parent.mkdir(parents=True, exist_ok=True)
    report_leftovers(clean_leftovers(out.parent, [out.name]), command)
    tmp = Path(tempfile.mkdtemp(prefix=tmp_prefix(out), dir=out.parent))
    try:
        os.chmod(tmp, dir_mode())
        (tmp / MARKER).write_text("written by distill; `--overwrite` may replace this folder\n")
        yield tmp
        if out.exists():
            old = out.with_name(f".{out.name}.distill-old-{os.getpid()}-{secrets.token_hex(4)}")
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
