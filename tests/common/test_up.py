"""``dreamctl up``: real service processes, supervised; a killed one comes back; Ctrl-C stops all."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import redis

from services.common.redis_server import connect, embedded_url, socket_path, stop_embedded

_STARTED = re.compile(r"started (\S+) \(pid (\d+)\)")


def _free_port_block(n: int) -> int:
    """A base port with ``n`` consecutive free ports above it (best effort)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n >= 65000:
            continue
        ok = True
        for p in range(base, base + n):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise RuntimeError("no free port block")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _answers(home: Path) -> bool:
    try:
        return bool(connect(embedded_url(home), home).ping())
    except (redis.exceptions.ConnectionError, OSError):
        return False


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return int(r.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)
    except OSError:
        return 0


def _cli(*args: str, home: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "DREAMCTL_HOME": str(home)}
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, env=env, timeout=120
    )


def test_dry_run_lists_the_plan_and_bad_counts_are_refused(tmp_path: Path) -> None:
    out = _cli("up", "--dry-run", "--retarget-workers", "3", "--base-port", "9100", home=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "retarget-worker-3" in out.stdout and "http://127.0.0.1:9100" in out.stdout
    assert "skipped" not in out.stdout, out.stdout
    lines = {line.split()[0]: line for line in out.stdout.splitlines()}
    assert "--checkpoint" not in lines["prior-api"], "no checkpoint yet: the server starts without one"
    assert lines["prior-train-worker-1"].split()[1:] == ["dreamctl", "prior", "train-worker"]
    # zenoh: the port follows --base-port (two stacks side by side), auth on unless --insecure
    assert (
        "--listen tcp/127.0.0.1:9110" in lines["gateway"]
        and "--connect tcp/127.0.0.1:9110" in lines["sim-robot"]
    )
    assert "--insecure" not in lines["gateway"] + lines["sim-robot"]
    assert not (tmp_path / "zenoh").exists()  # a dry run creates nothing
    out = _cli("up", "--dry-run", "--insecure", "--zenoh-port", "7600", home=tmp_path)
    lines = {line.split()[0]: line for line in out.stdout.splitlines()}
    assert "--insecure" in lines["gateway"] and "tcp/127.0.0.1:7600" in lines["sim-robot"]
    assert "--insecure" in lines["sim-robot"] and "WARNING" in out.stdout
    (tmp_path / "checkpoints" / "demo-prior").mkdir(parents=True)
    out = _cli("up", "--dry-run", "--prior-train-workers", "0", home=tmp_path)
    lines = {line.split()[0]: line for line in out.stdout.splitlines()}
    assert f"--checkpoint {tmp_path / 'checkpoints' / 'demo-prior'}" in lines["prior-api"]
    assert "prior-worker-1" in lines and "prior-train-worker-1" not in lines
    bad = _cli("up", "--dry-run", "--retarget-workers", "99", home=tmp_path)
    assert bad.returncode == 2 and "--retarget-workers" in bad.stderr and "0..32" in bad.stderr
    bad = _cli("up", "--dry-run", "--base-port", "80", home=tmp_path)
    assert bad.returncode == 2 and "--base-port" in bad.stderr


@pytest.mark.slow
def test_up_restarts_a_killed_service_and_stops_everything_on_sigint(tmp_path: Path) -> None:
    home = tmp_path / "home"
    base = _free_port_block(4)
    env = {**os.environ, "DREAMCTL_HOME": str(home), "PYTHONUNBUFFERED": "1"}
    args = ["up", "--retarget-workers", "1", "--trainer-workers", "0", "--no-sim", "--base-port", str(base)]
    args += ["--prior-workers", "0", "--prior-train-workers", "0"]
    args += ["--zenoh-port", str(_free_port_block(1))]
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    pids: dict[str, int] = {}
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 180
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if m := _STARTED.search(line):
                pids[m.group(1)] = int(m.group(2))
            if "Ctrl-C stops everything" in line:
                break
        text = "".join(lines)
        assert "retarget-api       up" in text and "gateway            up" in text, text
        assert "prior-api          up" in text, "a fresh home: the prior server starts with no checkpoint"
        assert {"retarget-api", "retarget-worker-1", "trainer-api", "gateway"} <= set(pids), text
        assert "NOT HEALTHY" not in text, text
        zenoh_dir = home / "zenoh"  # made by up before anything started: auth + ACL on by default
        assert "zenoh     auth + ACL on" in text and oct(zenoh_dir.stat().st_mode & 0o777) == "0o700"
        assert all(oct(f.stat().st_mode & 0o777) == "0o600" for f in zenoh_dir.glob("*.json"))

        os.kill(pids["retarget-worker-1"], signal.SIGKILL)
        os.kill(pids["retarget-api"], signal.SIGKILL)
        restarted: dict[str, int] = {}
        while len(restarted) < 2 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if (m := _STARTED.search(line)) and m.group(1) in ("retarget-worker-1", "retarget-api"):
                restarted[m.group(1)] = int(m.group(2))
        assert "retarget-worker-1 exited with code -9" in "".join(lines)
        assert set(restarted) == {"retarget-worker-1", "retarget-api"}
        assert restarted["retarget-api"] != pids["retarget-api"]
        for _ in range(300):  # the restarted API answers again
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{base}/healthz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.2)
        else:
            pytest.fail("restarted retarget-api never became healthy")

        # the embedded Redis is supervised like the rest: SIGKILLed, it comes back from its AOF
        assert "redis" in pids and "(supervised: restarted when it dies)" in text, text
        client = connect(embedded_url(home), home)
        client.set("up-probe", "kept")
        t0 = time.monotonic()
        os.kill(pids["redis"], signal.SIGKILL)
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if (m := _STARTED.search(line)) and m.group(1) == "redis":
                break
        assert "redis exited with code -9" in "".join(lines)
        for _ in range(300):
            if _answers(home) and _status(f"http://127.0.0.1:{base}/v1/datasets") == 200:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the APIs did not recover after the embedded Redis was killed")
        print(f"FIGURE up: redis SIGKILL -> API answers again in {time.monotonic() - t0:.2f} s")
        assert client.get("up-probe") == b"kept", "nothing acknowledged is lost"

        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
        children = [*restarted.values(), pids["gateway"], pids["trainer-api"]]
        for _ in range(50):
            if not any(_alive(p) for p in children):
                break
            time.sleep(0.1)
        assert not any(_alive(p) for p in children)
        assert not socket_path(home).exists() or not _answers(home), "up started Redis, so it stops it"
    finally:
        if proc.poll() is None:
            proc.kill()
        stop_embedded(home)


def test_a_supervisor_polled_alongside_restarts_its_child_while_the_services_start(tmp_path: Path) -> None:
    """``up``'s Redis is a separate supervisor: a Redis that dies while the APIs are still coming up
    must be restarted then, not after the (up to 120 s) start-up wait."""
    import os
    import signal as sig
    import time

    from services.cli.supervisor import ServiceSpec, Supervisor, SupervisorOptions

    fast = SupervisorOptions(backoff_s=0.2, poll_s=0.05)
    redis_like = Supervisor(
        [ServiceSpec("store", ("sleep",), command=("sleep", "60"))], tmp_path / "a", options=fast
    )
    never_up = Supervisor(
        [ServiceSpec("api", ("sleep",), url="http://127.0.0.1:9/", command=("sleep", "60"))],
        tmp_path / "b",
        options=fast,
    )
    redis_like.start()
    never_up.start()
    try:
        first = redis_like.states()["store"].pid
        assert first is not None
        os.kill(first, sig.SIGKILL)
        t0 = time.monotonic()
        late = never_up.wait_healthy(timeout_s=2.0, also_poll=(redis_like,))
        assert late == ["api"] and time.monotonic() - t0 >= 1.9
        store = redis_like.states()["store"]
        assert store.restarts >= 1 and store.pid not in (None, first)
    finally:
        redis_like.stop()
        never_up.stop()
