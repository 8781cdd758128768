"""The Orbbec SDK boundary: a quiet import, SDK logging, one process-wide ``Context``, error mapping.

* **Import.** ``pyorbbecsdk`` prints "load extensions from ..." on stdout when imported; the import
  runs with file descriptor 1 pointed at a temporary file and the text goes to the debug log, so
  ``--json`` output and pipes stay clean.
* **Logging.** The SDK writes ``./Log/OrbbecSDK.log.txt`` into the current folder and errors to the
  console. Before the first ``Context`` its file log goes to ``<cache>/orbbec-sdk-log/`` (``--verbose``
  says where) and its console log is switched off (``PROFUSION_ORBBEC_CONSOLE_LOG=1`` turns it back on).
* **Context.** Destroying the last SDK ``Context`` stalled for 60 s now and then (a logger thread
  join), so one ``Context`` per process is created and kept (:func:`shared_context`).
* **Errors.** Every SDK exception (``OBError``, and ``RuntimeError`` from ``Pipeline()``) becomes a
  one-line :class:`DeviceError` with what to do (:func:`device_error`, :func:`sdk_call`).
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from profusion_live.errors import DeviceError

log = logging.getLogger(__name__)

INSTALL_HINT = ("install the Orbbec SDK v2 binding: `pip install --no-deps pyorbbecsdk2` "
                "(its declared dependencies clash with ours; it runs fine without them)")
README = "drivers/README.md"

_lock = threading.Lock()
_contexts: dict[tuple[int, bool], Any] = {}
_logging_done: set[int] = set()


# ------------------------------------------------------------------------------------- import
def import_sdk() -> Any:
    """The ``pyorbbecsdk`` module, imported without letting it print on stdout."""
    if "pyorbbecsdk" in sys.modules and sys.modules["pyorbbecsdk"] is not None:
        return sys.modules["pyorbbecsdk"]
    try:
        with _fd1_to_log():
            import pyorbbecsdk as ob
    except ImportError as e:
        raise DeviceError(f"Orbbec SDK not available ({e}); {INSTALL_HINT}") from None
    return ob


@contextlib.contextmanager
def _fd1_to_log() -> Iterator[None]:
    """Run the block with fd 1 redirected to a temp file; what was printed goes to the debug log."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):  # no real fd 1 (embedded interpreters): import as is
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield
        finally:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace").strip()
            if text:
                log.debug("Orbbec SDK said on import: %s", text)


# ------------------------------------------------------------------------------------ logging
def sdk_log_dir() -> Path:
    from profusion_live.util import cache_dir

    d = cache_dir() / "orbbec-sdk-log"
    d.mkdir(parents=True, exist_ok=True)
    return d


def configure_sdk_logging(ob: Any) -> Path | None:
    """SDK file log into the cache folder, console log off; once per SDK module. Returns the folder."""
    if id(ob) in _logging_done:
        return sdk_log_dir()
    _logging_done.add(id(ob))
    ctx_cls, levels = getattr(ob, "Context", None), getattr(ob, "OBLogLevel", None)
    if ctx_cls is None or levels is None:
        return None
    d = sdk_log_dir()
    try:
        ctx_cls.set_logger_to_file(levels.INFO, str(d))
        console = levels.ERROR if os.environ.get("PROFUSION_ORBBEC_CONSOLE_LOG") == "1" else levels.NONE
        ctx_cls.set_logger_to_console(console)
    except Exception as e:  # noqa: BLE001 - an SDK without these calls: its defaults stay
        log.debug("could not route the Orbbec SDK log: %s", e)
        return None
    log.debug("Orbbec SDK log: %s", d / "OrbbecSDK.log.txt")
    return d


def nonet_config(ob: Any) -> str | None:
    """A copy of the SDK's bundled OrbbecSDKConfig*.xml with network enumeration off and the log
    folder set to :func:`sdk_log_dir` (None if not found)."""
    from profusion_live.util import cache_dir

    base = Path(getattr(ob, "__file__", "") or ".").resolve().parent
    for d in (base, base / "config", base / "shared", base / "pyorbbecsdk" / "config"):
        for src in sorted(d.glob("OrbbecSDKConfig*.xml")) if d.is_dir() else []:
            try:
                text = src.read_text(errors="replace")
            except OSError:
                continue
            text = re.sub(r"<EnumerateNetDevice>\s*true\s*</EnumerateNetDevice>",
                          "<EnumerateNetDevice>false</EnumerateNetDevice>", text, flags=re.IGNORECASE)
            out_dir = f"<OutputDir>{sdk_log_dir()}</OutputDir>"
            if re.search(r"<OutputDir>.*?</OutputDir>", text) and not re.search(r"<!--\s*<OutputDir>", text):
                text = re.sub(r"<OutputDir>.*?</OutputDir>", out_dir, text, count=1)
            else:
                text = re.sub(r"<Log>", "<Log>\n        " + out_dir, text, count=1)
            out = cache_dir() / "orbbec_nonet.xml"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
            return str(out)
    return None


# ------------------------------------------------------------------------------------ context
def shared_context(ob: Any, net: bool = False) -> Any:
    """The process-wide SDK ``Context`` (created once, never destroyed before exit)."""
    key = (id(ob), bool(net))
    with _lock:
        ctx = _contexts.get(key)
        if ctx is None:
            configure_sdk_logging(ob)
            with sdk_call("creating the SDK context"):
                cfg = None if net else nonet_config(ob)
                if cfg is None and not net:
                    log.debug("Orbbec SDK config not found; network discovery may stay on")
                ctx = ob.Context(cfg) if cfg is not None else ob.Context()
                if not net and hasattr(ctx, "enable_net_device_enumeration"):
                    with contextlib.suppress(Exception):
                        ctx.enable_net_device_enumeration(False)
            _contexts[key] = ctx
        return ctx


# ------------------------------------------------------------------------------------- errors
_RULES: tuple[tuple[str, str, str], ...] = (
    # (kind, regex over the SDK message, what the user does)
    ("permission", (r"LIBUSB_ERROR_ACCESS|access denied|insufficient permission|permission denied|errno 13|"
                    r"not permitted"), ""),
    ("busy", r"LIBUSB_ERROR_BUSY|resource busy|RESOURCE_BUSY|\bbusy\b|\bin use\b", ""),
    ("profile", (r"no matched .*profile|profile not found|no matched .*sensor|not support.*(?:profile|format|"
                 r"resolution)|invalid input"), ""),
    ("disconnected", r"disconnected|no such device|LIBUSB_ERROR_NO_DEVICE|CAMERA_DISCONNECTED|deactivated",
     "the camera went away: check the cable and the USB 3 port, replug it and start again"),
    ("depth_engine", r"depth ?engine",
     ("the Femto depth engine runs on the host GPU and needs OpenGL 4.4: check `glxinfo | grep 'OpenGL version'` "
      f"(see {README}, 'Femto Bolt')")),
    ("no_device", r"no device found|no matched usb device|device not found",
     "no Orbbec camera found: run `profusion devices` for USB and permission checks"),
    ("timeout", r"timeout|timed out", "the camera stopped sending frames: replug it; use a USB 3 port"),
)


def classify(message: str) -> str:
    """Which kind of SDK failure a message describes ('other' when none of the known ones)."""
    for kind, pattern, _ in _RULES:
        if re.search(pattern, message, flags=re.IGNORECASE):
            return kind
    return "other"


def _one_line(text: str, limit: int = 240) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def usb_holders() -> list[str]:
    """``"pid (name)"`` of other processes holding a USB or V4L2 device node open (best effort)."""
    me, out = os.getpid(), []
    proc = Path("/proc")
    try:
        pids = [p for p in proc.iterdir() if p.name.isdigit() and int(p.name) != me]
    except OSError:
        return []
    for p in pids:
        try:
            fds = list((p / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith(("/dev/bus/usb/", "/dev/video")):
                try:
                    name = (p / "comm").read_text().strip()
                except OSError:
                    name = "?"
                out.append(f"{p.name} ({name})")
                break
    return out


def device_error(exc: BaseException, action: str, *, offered: list[str] | None = None) -> DeviceError:
    """One-line :class:`DeviceError` for an SDK exception raised while ``action``, with a hint."""
    if isinstance(exc, DeviceError):
        return exc
    msg = _one_line(str(exc) or type(exc).__name__)
    kind = classify(msg)
    if kind == "permission":
        from profusion_live.capture.udev import udev_hint

        hint = f"no permission to open the camera: {udev_hint()}"
    elif kind == "busy":
        who = usb_holders()
        hint = ("the camera is in use by another process" + (f" ({', '.join(who[:5])})" if who else "")
                + ": close it (another profusion, OrbbecViewer, a ROS node) and try again")
    elif kind == "profile":
        hint = "the camera does not offer that stream mode"
        if offered:
            hint += "; it offers " + ", ".join(offered[:12]) + (" ..." if len(offered) > 12 else "")
        hint += " (pick one with --size / --fps)"
    else:
        hint = next((h for k, _, h in _RULES if k == kind), "") or f"see {README}; run `profusion devices`"
    return DeviceError(f"Orbbec SDK error while {action}: {msg} -- {hint}")


@contextlib.contextmanager
def sdk_call(action: str, offered: Any = None) -> Iterator[None]:
    """Turn any SDK exception in the block into :func:`device_error` (``offered``: list or callable)."""
    try:
        yield
    except DeviceError:
        raise
    except Exception as e:  # noqa: BLE001 - OBError, RuntimeError, ValueError, ... from the binding
        offers = None
        if offered is not None:
            try:
                offers = offered() if callable(offered) else list(offered)
            except Exception:  # noqa: BLE001
                offers = None
        raise device_error(e, action, offered=offers) from None


def describe_profiles(pl: Any) -> list[str]:
    """``"WxH@FPS FORMAT"`` of every video profile in a StreamProfileList (what a device offers)."""
    out = []
    for i in range(int(pl.get_count())):
        try:
            p = pl.get_stream_profile_by_index(i).as_video_stream_profile()
            fmt = p.get_format()
            s = f"{p.get_width()}x{p.get_height()}@{p.get_fps()} {getattr(fmt, 'name', fmt)}"
        except Exception as e:  # noqa: BLE001 - not a video profile
            log.debug("Orbbec SDK: profile %d skipped (%s)", i, e)
            continue
        if s not in out:
            out.append(s)
    return out
