"""The API manifest of the real ``pyorbbecsdk2`` binding, and a fake SDK built from it.

The manifest (``pyorbbecsdk2_manifest.json`` beside this file) lists, for the classes profusion's
Orbbec driver and its fakes touch, every method with its pybind signature(s), every property, and
every enum member with its value, as read from the installed binding. Regenerate it with::

    PYTHONPATH=. python tests/orbbec_manifest.py > tests/pyorbbecsdk2_manifest.json

(with ``pip install --no-deps pyorbbecsdk2`` done; no camera needed: the binding imports without one).

:func:`build_fake_sdk` turns hand-written behaviour classes into a fake ``pyorbbecsdk`` module and
refuses any name, parameter or enum value the manifest does not have, so the fakes cannot drift
from the real API. Methods the manifest has but a fake does not model raise the fake ``OBError``.
"""
from __future__ import annotations

import enum
import inspect
import json
import re
import sys
import types
from pathlib import Path
from typing import Any

MANIFEST_PATH = Path(__file__).with_name("pyorbbecsdk2_manifest.json")

#: Classes (and their methods) covered by the manifest: what the driver uses, plus the IMU API.
CLASSES = (
    "Context", "DeviceList", "Device", "DeviceInfo", "SensorList", "Sensor", "Pipeline", "Config",
    "StreamProfileList", "StreamProfile", "VideoStreamProfile", "AccelStreamProfile", "GyroStreamProfile",
    "Frame", "VideoFrame", "DepthFrame", "ColorFrame", "FrameSet", "AccelFrame", "GyroFrame", "OBAccelValue",
    "Filter", "AlignFilter", "OBCameraParam", "OBCameraIntrinsic", "OBCameraDistortion", "OBExtrinsic",
    "OBAccelIntrinsic", "OBGyroIntrinsic",
)
ENUMS = (
    "OBSensorType", "OBFormat", "OBStreamType", "OBFrameType", "OBFrameAggregateOutputMode", "OBAlignMode",
    "OBLogLevel", "OBCameraDistortionModel", "OBException", "OBStatus", "OBAccelFullScaleRange",
    "OBGyroFullScaleRange", "OBGyroSampleRate", "OBDeviceAccessMode",
)
FUNCTIONS = ("get_version",)
_PREFIX = re.compile(r"\bpyorbbecsdk\.(?:pyorbbecsdk\.)?")


def _signatures(name: str, doc: str | None) -> list[str]:
    out = []
    for line in (doc or "").splitlines():
        line = re.sub(r"^\d+\.\s+", "", line.strip())
        if line.startswith(name + "("):
            out.append(_PREFIX.sub("", line))
    generic = f"{name}(*args, **kwargs)"
    return [x for x in out if not x.startswith(generic)] if len(out) > 1 else out


def build_manifest(ob: Any) -> dict[str, Any]:
    """The manifest of the importable binding ``ob`` (the real ``pyorbbecsdk`` module)."""
    man: dict[str, Any] = {"binding": "pyorbbecsdk2", "version": str(getattr(ob, "__version__", "")),
                           "sdk_version": str(ob.get_version()), "classes": {}, "enums": {}, "functions": {}}
    for cname in CLASSES:
        cls = getattr(ob, cname)
        entry: dict[str, Any] = {"bases": [b.__name__ for b in cls.__bases__ if b.__name__ in CLASSES],
                                 "methods": {}, "static": {}, "properties": []}
        for k, v in sorted(cls.__dict__.items()):
            if k.startswith("_") and k != "__init__":
                continue
            if isinstance(v, property):
                entry["properties"].append(k)
            elif isinstance(v, staticmethod):
                entry["static"][k] = _signatures(k, getattr(cls, k).__doc__)
            elif callable(v):
                entry["methods"][k] = _signatures(k, v.__doc__)
        man["classes"][cname] = entry
    for ename in ENUMS:
        e = getattr(ob, ename)
        man["enums"][ename] = {k: int(v) for k, v in e.__members__.items()}
    man["errors"] = {"OBError": [b.__name__ for b in ob.OBError.__mro__[1:]]}
    for fname in FUNCTIONS:
        man["functions"][fname] = _signatures(fname, getattr(ob, fname).__doc__)
    return man


def load_manifest() -> dict[str, Any]:
    return json.loads(MANIFEST_PATH.read_text())


# ---------------------------------------------------------------------------------- the fake
def _params(sig: str) -> list[tuple[str, bool]]:
    """(name, has_default) of each parameter in a pybind signature string, ``self`` excluded."""
    inner = sig[sig.index("(") + 1: sig.rindex(") ->")] if ") ->" in sig else sig[sig.index("(") + 1: -1]
    out, depth, cur = [], 0, ""
    for ch in inner + ",":
        if ch in "([{<":
            depth += 1
        elif ch in ")]}>":
            depth -= 1
        if ch == "," and depth == 0:
            cur = cur.strip()
            if cur and cur.split(":")[0].strip() not in ("self", "*args", "**kwargs"):
                out.append((cur.split(":")[0].split("=")[0].strip(), "=" in cur))
            cur = ""
        else:
            cur += ch
    return out


def _check_impl(cname: str, mname: str, fn: Any, sigs: list[str]) -> None:
    """The fake's ``fn`` must accept the calls one of the real overloads accepts (arity, keyword names)."""
    if not sigs:
        return
    p = [q for q in inspect.signature(fn).parameters.values() if q.name != "self"]
    if any(q.kind in (q.VAR_POSITIONAL, q.VAR_KEYWORD) for q in p):
        return
    for sig in sigs:
        real = _params(sig)
        need = sum(1 for _, d in real if not d)
        if len(p) != len(real) or sum(1 for q in p if q.default is q.empty) > need:
            continue
        if all(r.startswith("arg") or r == q.name for (r, _), q in zip(real, p)):
            return
    raise AssertionError(f"fake {cname}.{mname}{inspect.signature(fn)} matches no real overload: {sigs}")


def build_fake_sdk(impls: dict[str, type], *, manifest: dict[str, Any] | None = None,
                   module_name: str = "pyorbbecsdk") -> types.ModuleType:
    """A fake ``pyorbbecsdk`` module: manifest enums, ``OBError``, and ``impls`` checked against the manifest.

    ``impls`` maps a manifest class name to a behaviour class. Its public methods must exist in the
    manifest (with a compatible signature); manifest methods it lacks raise ``OBError`` when called.
    Classes of the manifest with no ``impls`` entry exist but cannot be constructed.
    """
    man = manifest or load_manifest()
    ob = types.ModuleType(module_name)
    ob.__version__ = man["version"]
    ob._manifest = man

    class OBError(Exception):
        """Shaped like the binding's ``OBError``: an ``Exception`` subclass with the SDK's message."""

    OBError.__module__ = module_name
    ob.OBError = OBError
    for ename, members in man["enums"].items():
        setattr(ob, ename, enum.Enum(ename, members, module=module_name))
    for fname in man["functions"]:
        setattr(ob, fname, lambda: man["sdk_version"])
    unknown = set(impls) - set(man["classes"])
    if unknown:
        raise AssertionError(f"fake classes not in the real binding: {sorted(unknown)}")

    def unmodelled(cname: str, mname: str):
        def f(*a: Any, **k: Any) -> Any:
            raise OBError(f"fake SDK: {cname}.{mname} is not modelled by this fake")
        f.__name__ = mname
        return f

    built: dict[str, type] = {}

    def build(cname: str) -> type:
        if cname in built:
            return built[cname]
        entry = man["classes"][cname]
        bases = tuple(build(b) for b in entry["bases"]) or (object,)
        impl = impls.get(cname)
        ns: dict[str, Any] = {"__module__": module_name, "__qualname__": cname}
        allowed = set(entry["methods"]) | set(entry["static"]) | set(entry["properties"])
        for base in entry["bases"]:
            allowed |= _all_names(man, base)
        if impl is not None:
            for k, v in impl.__dict__.items():
                if k.startswith("_") and k != "__init__":
                    ns[k] = v  # private helpers of the fake
                    continue
                if k not in allowed:
                    raise AssertionError(f"fake {cname}.{k} does not exist in the real binding")
                sigs = entry["methods"].get(k) or entry["static"].get(k)
                fn = v.__func__ if isinstance(v, staticmethod) else v
                if sigs and callable(fn) and not isinstance(v, property):
                    _check_impl(cname, k, fn, sigs)
                ns[k] = v
        else:
            ns["__init__"] = unmodelled(cname, "__init__")
        for k in entry["methods"]:
            if k not in ns and not any(hasattr(b, k) for b in bases):
                ns[k] = unmodelled(cname, k)
        for k in entry["static"]:
            if k not in ns:
                ns[k] = staticmethod(unmodelled(cname, k))
        cls = type(cname, bases, ns)
        built[cname] = cls
        return cls

    for cname in man["classes"]:
        setattr(ob, cname, build(cname))
    return ob


def _all_names(man: dict[str, Any], cname: str) -> set[str]:
    e = man["classes"][cname]
    out = set(e["methods"]) | set(e["static"]) | set(e["properties"])
    for b in e["bases"]:
        out |= _all_names(man, b)
    return out


def compare(manifest: dict[str, Any], live: dict[str, Any]) -> list[str]:
    """Differences that would make the fake lie about the installed binding (empty = compatible)."""
    diffs = []
    for cname, e in manifest["classes"].items():
        le = live["classes"].get(cname)
        if le is None:
            diffs.append(f"class {cname} is gone")
            continue
        for kind in ("methods", "static"):
            for m, sigs in e[kind].items():
                if m not in le[kind]:
                    diffs.append(f"{cname}.{m} is gone")
                elif sigs != le[kind][m]:
                    diffs.append(f"{cname}.{m}: {sigs} -> {le[kind][m]}")
        for p in e["properties"]:
            if p not in le["properties"]:
                diffs.append(f"{cname}.{p} (property) is gone")
        if e["bases"] != le["bases"]:
            diffs.append(f"{cname} bases {e['bases']} -> {le['bases']}")
    for ename, members in manifest["enums"].items():
        lm = live["enums"].get(ename, {})
        for k, v in members.items():
            if lm.get(k) != v:
                diffs.append(f"{ename}.{k} = {v} -> {lm.get(k)}")
    if manifest.get("errors") != live.get("errors"):
        diffs.append(f"OBError bases {manifest.get('errors')} -> {live.get('errors')}")
    return diffs


if __name__ == "__main__":
    import os

    out = os.dup(1)
    os.dup2(2, 1)  # the binding prints "load extensions from ..." to fd 1 on import
    try:
        import pyorbbecsdk
    finally:
        sys.stdout.flush()
        os.dup2(out, 1)
    sys.stdout.write(json.dumps(build_manifest(pyorbbecsdk), indent=1, sort_keys=True) + "\n")
