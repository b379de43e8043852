"""``dreamctl demo`` end to end on the smoke preset: a real stack (``dreamctl up``), real jobs.

The command starts the stack itself (nothing listens on the test's ports), drives every stage
through the HTTP APIs, writes the report, stops the stack; a second run resumes (every stage
already done) and rewrites the report.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import main
from services.common.demo_data import demo_dir
from services.demo.report import line_chart, write_report

ROOT = Path(__file__).resolve().parents[2]


def _free_base_port() -> int:
    """A base port with 4 free ports after it (retarget, prior, trainer, gateway)."""
    for base in range(18300, 19300, 10):
        free = True
        for port in range(base, base + 4):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    free = False
                    break
        if free:
            return base
    raise RuntimeError("no free port range")


def test_line_chart_draws_series_and_gaps() -> None:
    svg = line_chart([0, 1, 2, 3], {"a": [0.0, 1.0, None, 2.0], "b": [1.0, 1.0, 1.0, 1.0]}, "x", "y")
    assert svg.startswith("<svg") and svg.count("<polyline") == 2 and svg.count("<circle") == 1
    assert "no data" in line_chart([], {"a": []}, "x", "y")


def test_report_of_an_unfinished_run_says_what_is_missing(tmp_path: Path) -> None:
    page = write_report(tmp_path, {"run_id": "r1", "config": {}, "stages": {}}).read_text()
    assert page.count("has not run yet") == 5 and "rerun <code>dreamctl demo</code>" in page


@pytest.mark.parametrize(
    ("args", "field"),
    [(["--preset", "huge"], "--preset"), (["--stage", "nap"], "--stage"), (["--run-id", "../x"], "--run-id")],
)
def test_bad_arguments_exit_2_naming_the_option(
    args: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["demo", "--home", str(tmp_path), *args]) == 2
    assert f"{field}:" in capsys.readouterr().err


def test_no_start_without_a_stack_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = _free_base_port()
    assert main(["demo", "--home", str(tmp_path), "--no-start", "--base-port", str(base)]) == 2
    assert "--no-start:" in capsys.readouterr().err


def test_smoke_demo_runs_every_stage_through_the_services_and_resumes(tmp_path: Path) -> None:
    home = tmp_path / "home"
    base = _free_base_port()
    env = os.environ | {
        "DREAMCTL_HOME": str(home),
        "DREAMCTL_DATA_ROOTS": str(demo_dir().parent),
        "PYTHONPATH": str(ROOT),
    }
    env.pop("REDIS_URL", None)
    cmd = [sys.executable, "-m", "services.cli", "demo", "--preset", "smoke", "--run-id", "t1"]
    cmd += ["--base-port", str(base)]
    first = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    run = home / "runs" / "demo-t1"
    log = (run / "stack.log").read_text(errors="replace")[-4000:] if (run / "stack.log").exists() else ""
    assert first.returncode == 0, f"{first.stdout[-4000:]}\n{first.stderr[-4000:]}\n--- stack\n{log}"
    assert "starting `dreamctl up`" in first.stdout and "stopping the stack" in first.stdout
    for stage in ("1/6 dataset", "2/6 prior", "3/6 batch", "4/6 policy", "5/6 robot", "6/6 report"):
        assert stage in first.stdout

    state = json.loads((run / "demo.json").read_text())
    stages = state["stages"]
    assert list(stages) == ["dataset", "prior", "batch", "policy", "robot", "report"]
    assert stages["dataset"]["data"]["status"]["counts"]["windows"] >= 1
    prior = stages["prior"]["data"]
    assert prior["status"]["step"] == 30 and prior["status"]["losses"]
    assert any(m["id"] == prior["model"] for m in prior["models"]["models"])
    batch = stages["batch"]["data"]["status"]
    assert batch["accepted"] >= 1 and batch["sampled"] >= batch["accepted"]
    policy = stages["policy"]["data"]
    assert policy["status"]["iteration"] == 1 and len(policy["curve"]["points"]) == 2
    assert policy["evaluation"]["episodes"] == 2
    robot_stage = stages["robot"]["data"]
    robot = robot_stage["status"]
    assert robot["ticks"] > 50 and robot["commands_sent"] > 50 and robot["policy"]
    # an autonomous policy, started with a task command; judged from the robot's state stream
    assert robot["task_command"]["target_pos"] == robot_stage["target"]
    assert not (run / "policy" / "reference.npz").exists()
    outcome = robot_stage["outcome"]
    assert outcome["samples"] > 100 and isinstance(outcome["upright"], bool)
    assert isinstance(outcome["success"], bool)
    for gif in ("reference.gif", "policy_eval.gif", "sim_robot.gif"):
        assert (run / gif).read_bytes()[:6] in (b"GIF87a", b"GIF89a"), gif
    page = (run / "report.html").read_text()
    assert "has not run yet" not in page and page.count("<svg") >= 3
    for gif in ("reference.gif", "policy_eval.gif", "sim_robot.gif"):
        assert f'src="{gif}"' in page
    assert "Success Ratio" in page and "acceptance rate" in page and "punch target" in page

    second = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr[-4000:]
    assert second.stdout.count("done in an earlier attempt") == 5
    assert json.loads((run / "demo.json").read_text())["stages"]["policy"] == stages["policy"]
