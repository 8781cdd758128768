"""One output folder written as one transaction: nothing lost, nothing mixed.

Every command that writes an output set (``reconstruct``, ``replay``, ``scan``, ``live-replay``,
``demo``) goes through :class:`OutputSet`:

1. **Lock** ``OUT``: an exclusive ``flock`` on the sibling ``.OUT.lock`` (holding the owner's pid).
   A second run into the same folder fails at once, naming that pid. The kernel drops the lock when
   the process dies, so a killed run never leaves a stale lock.
2. **Stage**: the new set is written into the sibling ``OUT.partial/``, created *before* any frame
   is processed, so an unwritable ``--out`` (a file, ``/proc``, a read-only filesystem) fails first.
3. **Swap** on :meth:`OutputSet.commit`: every file is fsynced, ``OUT`` is renamed to ``OUT.prev``,
   ``OUT.partial`` to ``OUT``, then ``OUT.prev`` is removed. A crash between the renames is repaired
   by the next run (``OUT.prev`` is put back when ``OUT`` is missing). A failed write (e.g. a full
   disk) removes ``OUT.partial`` and leaves the previous set untouched.

So ``OUT`` always holds one complete set written by one run, and only what that run wrote.
While a set is being written (:meth:`OutputSet.finishing`), the first SIGINT/SIGTERM is deferred
until the set is committed; a second one aborts (the previous set stays).

An existing ``OUT`` is replaced only when it is empty or an output set (it has the marker file
``.profusion-output`` or only output file names): ``--out ~`` never swaps a home folder away.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import TYPE_CHECKING

from profusion_live.errors import OutputError

if TYPE_CHECKING:
    from typing_extensions import Self  # typing.Self is Python 3.11+; annotations only

log = logging.getLogger(__name__)

MARKER = ".profusion-output"
#: Names an output set may hold (older sets have no marker file).
OUTPUT_NAMES = frozenset({
    MARKER, "trajectory.txt", "mesh.ply", "config.yaml", "report.json", "volume.npz", "live_mesh.ply",
    "mesh.png", "trajectory.png", "sequence", "mesh_again.ply"})
#: Test hook: while writing, create ``$PROFUSION_TEST_PAUSE_WRITE.paused`` and wait until the file
#: ``$PROFUSION_TEST_PAUSE_WRITE`` exists (at most 60 s), so a test can send signals at that moment.
PAUSE_ENV = "PROFUSION_TEST_PAUSE_WRITE"


def _why(e: OSError) -> str:
    if e.errno is not None and e.errno in errno.errorcode:
        return f"{os.strerror(e.errno)} ({errno.errorcode[e.errno]})"
    return str(e)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            p = Path(dirpath) / name
            if p.is_symlink():
                continue
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def is_output_set(path: Path) -> bool:
    """True when ``path`` is a folder that may be replaced: empty, marked, or holding only output names."""
    try:
        names = {p.name for p in path.iterdir()}
    except OSError:
        return False
    return not names or MARKER in names or names <= OUTPUT_NAMES


class OutputSet:
    """The transaction around one output folder; see the module docstring.

    Use as a context manager: on entry the folder is locked and ``self.dir`` (the staging folder)
    created; write everything into ``self.dir``, then call :meth:`commit`. Leaving the block
    without a commit (an exception, Ctrl-C) removes the staging folder and keeps the previous set.
    """

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.out = Path(out)
        name = self.out.name
        if not name or name in (".", ".."):
            self.out = Path(os.path.abspath(self.out))
            name = self.out.name
        self.parent = self.out.parent
        self.dir = self.parent / f"{name}.partial"
        self.prev = self.parent / f"{name}.prev"
        self.lock_path = self.parent / f".{name}.lock"
        self._lock_fd: int | None = None
        self.committed = False
        self.interrupted = False
        """True when a SIGINT/SIGTERM arrived while the set was being written (and was deferred)."""

    # -- lock -------------------------------------------------------------------------------------
    def _acquire(self) -> None:
        try:
            self.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create the output folder's parent {self.parent}: {_why(e)}") from None
        while True:
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise OutputError(f"cannot write to {self.parent} (for --out {self.out}): {_why(e)}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
                finally:
                    os.close(fd)
                raise OutputError(f"{self.out} is being written by another profusion run (pid {holder}); "
                                  f"wait for it to finish or choose another --out") from None
            # The holder may have removed the lock file between our open and flock: retry on a new one.
            try:
                same = os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd

    def _release(self) -> None:
        if self._lock_fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.lock_path)  # unlink while locked: a waiting run re-checks the inode
        os.close(self._lock_fd)
        self._lock_fd = None

    # -- staging ----------------------------------------------------------------------------------
    def _repair(self) -> None:
        """Finish or undo a swap that a crash interrupted, and drop a dead run's staging folder."""
        if self.prev.exists():
            if not self.out.exists():
                os.rename(self.prev, self.out)
                log.warning("restored %s from %s (a previous run was interrupted during the swap)",
                            self.out, self.prev.name)
            else:
                shutil.rmtree(self.prev, ignore_errors=True)
        if self.dir.exists() or self.dir.is_symlink():
            if self.dir.is_dir() and not self.dir.is_symlink():
                shutil.rmtree(self.dir, ignore_errors=True)
            else:
                self.dir.unlink()

    def open(self) -> Self:
        """Lock ``out`` and create the staging folder; OutputError (one line) if either is impossible."""
        if self.out.exists() and not self.out.is_dir():
            raise OutputError(f"--out {self.out} exists and is not a folder")
        self._acquire()
        try:
            self._repair()
            if self.out.is_dir() and not is_output_set(self.out):
                other = sorted(p.name for p in self.out.iterdir() if p.name not in OUTPUT_NAMES)
                raise OutputError(f"--out {self.out} holds files that are not profusion outputs ({other[0]!r}"
                                  f"{f' and {len(other) - 1} more' if len(other) > 1 else ''}); "
                                  f"choose a new or empty folder")
            try:
                self.dir.mkdir()
                (self.dir / MARKER).write_text("profusion_live output set\n")
            except OSError as e:
                raise OutputError(f"cannot write to {self.parent} (for --out {self.out}): {_why(e)}") from None
        except BaseException:
            self._release()
            raise
        return self

    def commit(self) -> None:
        """fsync the staged set and swap it in for ``out`` (the previous set is kept until this succeeded)."""
        try:
            _fsync_tree(self.dir)
            had_prev = self.out.exists()
            if had_prev:
                os.rename(self.out, self.prev)
            try:
                os.rename(self.dir, self.out)
            except OSError:
                if had_prev:
                    os.rename(self.prev, self.out)
                raise
            _fsync_dir(self.parent)
        except OSError as e:
            self.abort()
            raise OutputError(f"could not write the outputs to {self.out}: {_why(e)}; "
                              f"the previous contents of {self.out} are unchanged") from None
        if had_prev:
            shutil.rmtree(self.prev, ignore_errors=True)
        self.committed = True
        self._release()

    def abort(self) -> None:
        """Remove the staging folder and release the lock; ``out`` keeps its previous set."""
        if self.dir.exists():
            shutil.rmtree(self.dir, ignore_errors=True)
        self._release()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        if self.committed:
            return
        self.abort()
        if isinstance(e, KeyboardInterrupt):
            log.warning("aborted: nothing written; %s keeps its previous contents", self.out)
        if isinstance(e, OSError):  # a failed write (full disk, I/O error): one line, the old set is intact
            raise OutputError(f"could not write the outputs to {self.out}: {_why(e)}; "
                              f"the previous contents of {self.out} are unchanged") from None

    # -- signals while writing ------------------------------------------------------------------
    @contextlib.contextmanager
    def finishing(self) -> Iterator[OutputSet]:
        """Defer the first SIGINT/SIGTERM while the set is written; a second one aborts (KeyboardInterrupt)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        got: list[int] = []

        def handler(signum: int, frame: FrameType | None) -> None:
            got.append(signum)
            if len(got) == 1:
                self.interrupted = True
                log.warning("interrupted while writing the outputs: finishing them first "
                            "(interrupt again to abort; %s then keeps its previous contents)", self.out)
                return
            raise KeyboardInterrupt

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            _pause_hook()
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def _pause_hook() -> None:
    """The test hook of :data:`PAUSE_ENV` (no effect unless that variable is set)."""
    p = os.environ.get(PAUSE_ENV)
    if not p:
        return
    Path(p + ".paused").write_text(str(os.getpid()))
    t0 = time.monotonic()
    while not Path(p).exists() and time.monotonic() - t0 < 60:
        time.sleep(0.05)


def written_names(out: Path) -> list[str]:
    """The names in an output set, as listed in the command summaries (the marker left out)."""
    try:
        return sorted(p.name + ("/" if p.is_dir() else "") for p in Path(out).iterdir() if p.name != MARKER)
    except OSError:
        return []
