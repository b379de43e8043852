"""Contracts are light: importing every ``protos`` module loads no training or physics stack."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_PROBE = """
import importlib, json, pkgutil, sys
import protos
names = sorted(m.name for m in pkgutil.iter_modules(protos.__path__, "protos."))
for name in names:
    importlib.import_module(name)
heavy = ("rsl_rl", "tensordict", "torch", "mujoco", "jax", "services")
print(json.dumps({"modules": names, "loaded": [h for h in heavy if h in sys.modules]}))
"""


def test_every_protos_module_imports_without_a_training_stack() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(report["modules"]) >= 15, report  # the probe really walked the package
    # services.* covers services.cli and every service: a contract never imports an implementation
    assert report["loaded"] == [], report


_COMMON_PROBE = """
import importlib, json, pkgutil, sys
import services.common
names = sorted(m.name for m in pkgutil.walk_packages(services.common.__path__, "services.common."))
for name in names:
    importlib.import_module(name)
apps = ("services.cli", "services.prior", "services.retarget", "services.trainer", "services.robot_gateway",
        "services.demo")
print(json.dumps({"modules": names, "loaded": sorted({m for m in sys.modules if m.startswith(apps)})}))
"""


def test_the_shared_library_imports_no_cli_and_no_service() -> None:
    """``services/common`` is a library: importing all of it loads neither the CLI nor any service."""
    out = subprocess.run(
        [sys.executable, "-c", _COMMON_PROBE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(report["modules"]) >= 20, report
    assert report["loaded"] == [], report
