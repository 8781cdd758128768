"""``profusion devices``: which depth cameras are attached, which backends see them, what is missing.

USB enumeration (pyusb) needs no permissions; opening a device does, which is what the udev rule in
``drivers/`` grants. Nothing here raises when pyusb, libusb or an SDK is missing: each gap becomes a
line of advice.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from profusion_live.capture.udev import DRIVERS_DIR, RULE_NAME, udev_hint  # noqa: F401 - part of this module's API

ORBBEC_VID = 0x2BC5
#: Orbbec USB product ids -> model names (from the SDK's udev rules and product pages).
ORBBEC_MODELS: dict[int, str] = {
    0x0401: "Astra", 0x0402: "Astra S", 0x0403: "Astra Pro", 0x0404: "Astra Mini",
    0x0632: "Astra+", 0x0633: "Astra+ S", 0x0636: "Astra+", 0x0637: "Astra+ S",
    0x0635: "Femto", 0x0638: "Femto W", 0x0669: "Femto Mega", 0x066B: "Femto Bolt",
    0x0660: "Astra 2", 0x0670: "Gemini 2", 0x0671: "Gemini 2 XL", 0x0673: "Gemini 2 L",
    0x0800: "Gemini 335", 0x0801: "Gemini 330", 0x0804: "Gemini 335L", 0x0807: "Gemini 336L",
}
#: Which backend to use per model family.
LEGACY_OPENNI = {0x0401, 0x0402, 0x0403, 0x0404}

def model_name(pid: int) -> str:
    return ORBBEC_MODELS.get(int(pid), f"unknown Orbbec model (pid {int(pid):04x})")


@dataclass
class UsbCamera:
    bus: int
    address: int
    vid: int
    pid: int
    model: str
    serial: str = ""
    accessible: bool | None = None
    problem: str = ""

    def line(self) -> str:
        s = f"USB {self.bus:03d}:{self.address:03d}  {self.vid:04x}:{self.pid:04x}  Orbbec {self.model}"
        if self.serial:
            s += f"  serial {self.serial}"
        if self.problem:
            s += f"  [{self.problem}]"
        return s


@dataclass
class DeviceReport:
    usb: list[UsbCamera] = field(default_factory=list)
    backends: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def found(self) -> bool:
        return bool(self.usb) or any(self.backends.values())


def _usb_backend() -> Any | None:
    """pyusb's libusb1 backend on the bundled ``libusb-package`` library when the system has no libusb.

    pyusb's own lookup ignores already-loaded libraries, so without a system libusb it must be handed
    the backend explicitly. ``None`` = let pyusb find the system's.
    """
    import ctypes.util

    if ctypes.util.find_library("usb-1.0"):
        return None
    try:
        import libusb_package

        return libusb_package.get_libusb1_backend()
    except Exception:  # noqa: BLE001 - no bundled library either: pyusb reports NoBackendError below
        return None


def scan_usb(usb_core: Any | None = None) -> tuple[list[UsbCamera], list[str]]:
    """Orbbec cameras on the USB bus (pyusb); notes explain a missing library or permissions."""
    notes: list[str] = []
    if usb_core is None:
        try:
            import usb.core
        except ImportError:
            return [], ["pyusb is not installed (`pip install pyusb`): USB devices were not listed"]
        usb_core = usb.core
    kw: dict[str, Any] = {}
    backend = _usb_backend()
    if backend is not None:
        kw["backend"] = backend
    try:
        devs = list(usb_core.find(find_all=True, idVendor=ORBBEC_VID, **kw) or [])
    except Exception as e:  # noqa: BLE001 - NoBackendError when libusb is missing, and friends
        name = type(e).__name__
        hint = " (install libusb: `sudo apt install libusb-1.0-0`)" if "Backend" in name else ""
        return [], [f"USB enumeration failed: {name}: {e}{hint}"]
    out = []
    for d in devs:
        pid = int(d.idProduct)
        cam = UsbCamera(int(getattr(d, "bus", 0) or 0), int(getattr(d, "address", 0) or 0), int(d.idVendor), pid,
                        model_name(pid))
        try:
            cam.serial = str(d.serial_number or "")
            cam.accessible = True
        except Exception as e:  # noqa: BLE001 - USBError errno 13 / ValueError "no langid" without the rule
            cam.accessible = False
            msg = str(e)
            if "Access denied" in msg or "Errno 13" in msg or "langid" in msg or "ermission" in msg:
                cam.problem = "no permission to open"
            else:
                cam.problem = f"cannot read serial: {msg}"
        out.append(cam)
    if any(c.accessible is False for c in out):
        notes.append("some cameras cannot be opened by this user: " + udev_hint())
    for c in out:
        if c.pid in LEGACY_OPENNI:
            notes.append(f"{c.model}: use --camera openni2 with Orbbec's OpenNI SDK (OPENNI2_REDIST)")
    return out, notes


def scan(*, usb_core: Any | None = None, orbbec_sdk: Any | None = None, openni_binding: Any | None = None,
         try_orbbec: bool = True, try_openni: bool = True, openni2_redist: str | None = None) -> DeviceReport:
    from profusion_live.errors import DeviceError

    rep = DeviceReport()
    rep.usb, rep.notes = scan_usb(usb_core)
    if try_orbbec:
        from profusion_live.capture.orbbec import list_orbbec

        try:
            rep.backends["orbbec"] = list_orbbec(orbbec_sdk)
        except DeviceError as e:
            rep.backends["orbbec"] = []
            rep.notes.append(f"orbbec backend unavailable: {e}")
    if try_openni:
        from profusion_live.capture.openni2 import list_openni2

        try:
            rep.backends["openni2"] = list_openni2(openni2_redist, openni_binding)
        except DeviceError as e:
            rep.backends["openni2"] = []
            rep.notes.append(f"openni2 backend unavailable: {e}")
    from profusion_live.capture.v4l2 import list_video_devices

    rep.backends["v4l2"] = [{"backend": "v4l2", "model": "V4L2 video device (colour only)", "serial": "", "uri": p}
                            for p in list_video_devices()]
    return rep


def format_report(rep: DeviceReport) -> str:
    lines: list[str] = []
    if rep.usb:
        lines.append("Orbbec cameras on USB:")
        lines += ["  " + c.line() for c in rep.usb]
    for name, devs in rep.backends.items():
        if devs:
            lines.append(f"{name} backend sees:")
            lines += [f"  {d.get('model', '')}  {d.get('uri', '')}  {d.get('serial', '')}".rstrip() for d in devs]
    if not rep.found:
        lines.append("No depth camera found.")
        lines.append("  - plug the camera into a USB 3 port (Femto/Gemini need USB 3) and check `lsusb | grep 2bc5`")
        lines.append("  - if it shows up there but cannot be opened: " + udev_hint())
        lines.append("  - to try everything without a camera: "
                     "profusion record --camera replay:DATASET_DIR --out s.mcap")
    if rep.notes:
        lines.append("notes:")
        lines += [f"  - {n}" for n in rep.notes]
    return "\n".join(lines)
