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
