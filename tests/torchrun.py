"""Run a Python script alone or under ``torch.distributed.run`` on this machine (distributed tests)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_script(tmp: Path, source: str, args: list[str], procs: int) -> subprocess.CompletedProcess[str]:
    """Write ``source`` to ``tmp/train_script.py`` and run it with ``args`` in ``procs`` processes.

    One process: plain Python; more: ``torch.distributed.run`` on a free local port. The child
    sees only the repository on its path, one OpenMP thread and ``tmp`` as its home.
    """
    tmp.mkdir(parents=True, exist_ok=True)
    script = tmp / "train_script.py"
    script.write_text(source)
    cmd = [sys.executable, str(script), *args]
    if procs > 1:
        cmd[1:1] = [
            "-m",
            "torch.distributed.run",
            f"--nproc_per_node={procs}",
            f"--master_port={_free_port()}",
            "--master_addr=127.0.0.1",
        ]
    env = {
        "PYTHONPATH": str(ROOT),
        "PATH": "/usr/bin:/bin",
        "OMP_NUM_THREADS": "1",
        "HOME": str(tmp),
        "DREAMCTL_HOME": str(tmp / "home"),
    }
    return subprocess.run(cmd, cwd=tmp, env=env, timeout=600, capture_output=True, text=True)
