"""Small shared helpers with no engine dependencies: atomic file writes, image files read/written by bytes
(any path), a prefetch thread, and the one way the package imports Open3D (with a bundled libusb when the system has none)."""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import queue
import sys
import tempfile
import threading
from collections.abc import Generator, Iterable
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)


def _umask() -> int:
    """The process umask (read without changing it for other threads where the OS allows)."""
    try:  # Linux: /proc/self/status has "Umask:\t0022"
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def atomic_write(path: str | os.PathLike[str], data: bytes | str | Iterable[bytes]) -> None:
    """Write ``data`` (bytes, text, or byte chunks written in turn) to ``path`` via a temporary file in the same
    folder, fsync, then rename.

    An existing file is replaced whole or not at all; the temporary file is removed on error.
    The file gets the permissions a plain ``open(path, "w")`` would (0666 minus the umask), not
    mkstemp's private 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            if isinstance(data, (str, bytes)):
                f.write(data.encode() if isinstance(data, str) else data)
            else:
                for chunk in data:
                    f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def read_image(path: str | os.PathLike[str], flags: int | None = None) -> Any:
    """Decode the image file at ``path`` (``cv2.imdecode`` of the bytes read by Python), or None when it is
    missing, unreadable or not an image.

    ``cv2.imread`` takes the path as a C string and crashes (or fails) on paths that are not valid
    UTF-8; reading the bytes in Python works for every path the OS accepts. ``flags`` default:
    ``cv2.IMREAD_UNCHANGED``.
    """
    import cv2
    import numpy as np

    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    if not data:
        return None
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
    except cv2.error:
        return None


def write_image(path: str | os.PathLike[str], img: Any, params: list[int] | None = None) -> None:
    """Encode ``img`` by the file extension of ``path`` (``cv2.imencode``) and write the bytes with Python
    (any path the OS accepts, see :func:`read_image`); OSError if it cannot be encoded or written."""
    import cv2

    ok, buf = cv2.imencode(Path(path).suffix or ".png", img, params or [])
    if not ok:
        raise OSError(f"could not encode an image for {path}")
    with open(path, "wb") as f:
        f.write(buf.tobytes())


def cache_dir() -> Path:
    """The package's cache folder: ``$PROFUSION_CACHE_DIR`` when set and non-empty, else ``~/.cache/profusion_live``.

    The one definition (particle sets, the JIT-built kernels, SDK logs and shims). Not created here.
    """
    env = os.environ.get("PROFUSION_CACHE_DIR", "").strip()
    return Path(env).expanduser() if env else Path.home() / ".cache" / "profusion_live"


def progress_enabled(requested: bool = True) -> bool:
    """Whether to show a progress bar: asked for, and stderr is a terminal (logs and pipes stay readable)."""
    try:
        return bool(requested) and sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stderr
        return False


_LIBUSB_LOADED: str | None = None


def libusb_path() -> str | None:
    """Path of a usable libusb-1.0: the system's when it has one, else the ``libusb-package`` wheel's.

    ``None`` when neither exists. The bundled copy is loaded once, globally, so that libraries linked
    against ``libusb-1.0.so.0`` (Open3D's wheel, pyusb) find the already-loaded soname.
    """
    global _LIBUSB_LOADED
    if _LIBUSB_LOADED is not None:
        return _LIBUSB_LOADED
    system = ctypes.util.find_library("usb-1.0")
    if system:
        _LIBUSB_LOADED = system
        return system
    try:
        import libusb_package
    except ImportError:
        return None
    path = libusb_package.get_library_path()
    if path is None:
        return None
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    _LIBUSB_LOADED = str(path)
    log.debug("loaded bundled libusb from %s", path)
    return _LIBUSB_LOADED


def import_open3d() -> Any:
    """``import open3d`` through the one door: makes sure a libusb is loaded first (see ``libusb_path``).

    Raises ``ImportError`` with a one-line reason when Open3D cannot be imported.
    """
    libusb_path()
    import open3d

    return open3d


def prefetch(items: Iterable[T], depth: int, name: str,
             error: type[Exception] = RuntimeError) -> Generator[T, None, None]:
    """Iterate ``items`` in a background thread, at most ``depth`` ahead (a bounded queue).

    Exceptions of the producer are raised in the consumer; closing the generator early
    (``break``, ``close()``) stops and joins the thread (no thread is left running).
    """
    q: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: tuple[str, Any]) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for x in items:
                if stop.is_set() or not put(("item", x)):
                    return
            put(("end", None))
        except BaseException as e:  # noqa: BLE001 - surfaced in the consumer
            put(("error", e))

    t = threading.Thread(target=work, name=name, daemon=True)
    t.start()
    try:
        while True:
            try:
                kind, x = q.get(timeout=0.5)
            except queue.Empty:
                if not t.is_alive() and q.empty():
                    raise error(f"{name}: producer thread ended unexpectedly") from None
                continue
            if kind == "end":
                return
            if kind == "error":
                raise x
            yield x
    finally:
        stop.set()
        while True:
            try:
                q.get_nowait()
            except queue.Empty:
                break
        t.join(timeout=10.0)
        if t.is_alive():  # pragma: no cover - a producer stuck for > 10 s in one item
            log.warning("%s: prefetch thread did not stop within 10 s", name)
