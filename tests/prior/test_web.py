"""The prior server's web page, end to end in headless Chromium against a live server.

A real uvicorn server (tiny checkpoint, real sampling and F_post, embedded Redis) serves the page;
``services/prior/web/e2e.mjs`` (playwright-core driving Debian's Chromium) types a prompt, places a
constraint, clicks Sample, waits for the 3D view and the G1's meshes and takes a screenshot; it reads
back the pixels the meshes cover and link positions at chosen frames and while the animation plays,
which must equal MuJoCo's forward kinematics of the returned trajectory. Setup installs Debian's
``chromium`` when it is missing (apt, as root) and the page's npm packages when they are missing.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import struct
import subprocess
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import mujoco
import numpy as np
import pytest
import uvicorn

from protos.embodiment import JOINT_NAMES, load_model
from services.common.redis_server import ensure_embedded, stop_embedded
from services.prior.api.app import create_app
from services.prior.api.robot_model import g1_robot
from services.prior.api.web import THREE_DIR, WEB_DIR
from tests.prior.server_env import settings_for

CHROMIUM = "/usr/bin/chromium"


def _ensure_browser() -> str:
    if not Path(CHROMIUM).exists():
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            pytest.fail("the web test needs Debian's chromium: apt-get install -y chromium chromium-driver")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "install", "-y", "-q", "chromium", "chromium-driver"], check=True, env=env)
    if not (WEB_DIR / "node_modules" / "playwright-core").is_dir() or not THREE_DIR.is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=WEB_DIR, check=True)
    return CHROMIUM


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server_url(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    home = tmp_path_factory.mktemp("prior-web")
    ensure_embedded(home)
    app = create_app(settings_for(home, tiny_checkpoint, batch_window_ms=0))
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", log_config=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    yield url
    server.should_exit = True
    thread.join(timeout=30)
    stop_embedded(home)


def _png_size_and_colours(path: Path) -> tuple[int, int, int]:
    """Width, height and number of distinct RGB(A) pixel values of a PNG (8-bit, no interlace)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat = 8, b""
    w = h = 0
    channels = 4
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", body[:10])
            assert depth == 8
            channels = {2: 3, 6: 4}[colour]
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    raw = zlib.decompress(idat)
    stride = w * channels + 1
    rows = [raw[r * stride + 1 : (r + 1) * stride] for r in range(0, h, max(1, h // 50))]  # sampled rows
    colours = {row[i : i + channels] for row in rows for i in range(0, len(row), channels * 7)}
    return w, h, len(colours)


def _mujoco_link_positions(trajectory: dict, frame: int, links: list[str]) -> dict[str, np.ndarray]:
    """World positions of ``links`` at ``frame`` of a trajectory (JSON arrays), by ``mj_kinematics``."""
    model = load_model("mesh")
    data = mujoco.MjData(model)
    data.qpos[:3] = trajectory["root_pos"][frame]
    data.qpos[3:7] = trajectory["root_quat"][frame]
    for i, name in enumerate(JOINT_NAMES):
        data.qpos[model.joint(name).qposadr[0]] = trajectory["joint_pos"][frame][i]
    mujoco.mj_kinematics(model, data)
    return {n: data.body(n).xpos.copy() for n in links}


def test_page_is_served_with_its_config_and_three_js(server_url: str) -> None:
    http = httpx.Client(timeout=60.0)  # the suite shares 2 cores with servers and workers
    page = http.get(server_url + "/")
    assert page.status_code == 200 and "dreamctl prior" in page.text
    assert '"right_wrist"' in page.text and "__DREAMCTL_CONFIG__" not in page.text
    assert http.get(server_url + "/static/web/app.js").status_code == 200
    assert http.get(server_url + "/static/web/robot.js").status_code == 200
    loader = http.get(server_url + "/static/three/examples/jsm/loaders/STLLoader.js")
    assert loader.status_code == 200 and "class STLLoader" in loader.text
    three = http.get(server_url + "/static/three/build/three.module.js")
    assert three.status_code == 200 and "three.core.js" in three.text
    assert http.get(server_url + "/static/web/../../app.py").status_code == 404


@pytest.mark.slow
def test_prompt_in_headless_chromium_renders_a_trajectory(server_url: str, tmp_path: Path) -> None:
    exe = _ensure_browser()
    shot = tmp_path / "page.png"
    out = subprocess.run(
        ["node", str(WEB_DIR / "e2e.mjs"), server_url + "/", str(shot), exe],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["state"] == "rendered", result
    assert result["frames"] == 60  # 3 s at 20 fps
    assert any(v.startswith("constraint error") for v in result["verdicts"]), result
    assert any(v.startswith("root_height:") for v in result["verdicts"]), result
    assert result["download"] is True
    assert not [line for line in result["logs"] if line.startswith("pageerror")], result["logs"]
    w, h, colours = _png_size_and_colours(shot)
    assert (w, h) == (1280, 800) and colours > 20  # a drawn page, not a blank one

    # The target's label carries the robot-measured error when the server sent one, else the decoded.
    # (A server measuring on the robot also sends decoded_constraint_error_m; an older one does not.)
    (err,) = result["sample"]["constraint_errors"]
    measured = "decoded_constraint_error_m" in result["sample"] and err["mean_m"] is not None
    source = "robot" if measured else "decoded"
    assert len(result["labels"]) == 1 and result["labels"][0].startswith("right_wrist "), result["labels"]
    assert result["labels"][0].endswith(f" cm ({source})"), result["labels"]

    # The robot's meshes are loaded and drawn: every mesh of the description has vertices, and the
    # meshes cover a robot-sized patch of the canvas at frame 0.
    assert result["robotState"] == "loaded"
    robot = result["robot"]
    n_meshes = sum(len(b.meshes) for b in g1_robot().description.bodies)
    assert robot["meshes"] == robot["meshesWithVertices"] == n_meshes == 35
    assert robot["visible"] is True
    cw, ch = robot["canvas"]
    x0, y0, x1, y1 = robot["bbox"]
    assert robot["covered"] > 2000, robot["covered"]
    assert 0 <= x0 < x1 < cw and 0 <= y0 < y1 < ch and y1 - y0 > 100, robot["bbox"]
    assert robot["keypointPixels"] > 200, robot["keypointPixels"]  # the overlay toggles on

    # Links sit where MuJoCo's FK of the returned trajectory puts them, and move as frames change.
    traj = robot["trajectory"]
    links = list(robot["frames"]["0"])
    seen = dict(robot["frames"])
    seen[str(robot["playA"]["frame"])] = robot["playA"]["links"]
    seen[str(robot["playB"]["frame"])] = robot["playB"]["links"]
    for frame, got in seen.items():
        want = _mujoco_link_positions(traj, int(frame), links)
        for n in links:
            np.testing.assert_allclose(got[n], want[n], atol=1e-4, err_msg=f"{n} at frame {frame}")
    last = str(len(traj["joint_pos"]) - 1)
    wrist = "right_wrist_yaw_link"
    assert np.linalg.norm(np.subtract(robot["frames"]["0"][wrist], robot["frames"][last][wrist])) > 1e-3
    assert robot["playA"]["frame"] != robot["playB"]["frame"], (
        robot["playA"]["frame"],
        robot["playB"]["frame"],
    )
    moved = [
        np.linalg.norm(np.subtract(robot["playA"]["links"][n], robot["playB"]["links"][n])) for n in links
    ]
    assert max(moved) > 1e-4, moved
