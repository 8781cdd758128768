"""The udev rule that lets a user open Orbbec cameras, and the one line of advice that names it.

A leaf module (no imports from the rest of ``capture``): the device scan and the SDK error mapping both
give this advice without importing each other.
"""
from __future__ import annotations

from pathlib import Path

RULE_NAME = "99-profusion-orbbec.rules"
DRIVERS_DIR = Path(__file__).resolve().parents[2] / "drivers"


def udev_hint() -> str:
    rule = DRIVERS_DIR / RULE_NAME
    where = str(rule) if rule.is_file() else f"drivers/{RULE_NAME} in the profusion_live checkout"
    return (f"install the udev rule: sudo cp {where} /etc/udev/rules.d/ && sudo udevadm control --reload-rules "
            "&& sudo udevadm trigger, then replug the camera (see drivers/README.md)")
