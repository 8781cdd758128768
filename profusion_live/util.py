"""Small shared helpers with no engine dependencies: atomic file writes and a prefetch thread."""
from __future__ import annotations

import logging
import os
import queue
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)


def atomic_write(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync, then rename.

    An existing file is replaced whole or not at all; the temporary file is removed on error.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def prefetch(items: Iterable[T], depth: int, name: str, error: type[Exception] = RuntimeError) -> Iterator[T]:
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
