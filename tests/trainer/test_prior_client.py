"""The prior batch client against a real HTTP server speaking the prior's TrajectoryPage contract."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np
import pytest

from protos.errors import InvalidInput
from protos.trajectory import RobotTrajectory
from services.trainer.prior_client import fetch_batch
from services.trainer.references import ReferenceBank, load_trajectories

INSTANCE: dict[str, Any] = {
    "task": "punch",
    "text": "a person punches with the right wrist",
    "num_frames": 100,
    "targets": [{"keypoint": "right_wrist", "frames": [60], "xyz": [[0.5, -0.1, 1.0]], "role": "goal"}],
    "events": {"contact": 60},
}


@pytest.fixture
def server(reference_dir: Path) -> Iterator[tuple[str, list[str]]]:
    clips = [RobotTrajectory.load(p) for p in sorted(reference_dir.glob("*.npz"))]
    seen: list[str] = []

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            url = urlparse(self.path)
            seen.append(self.path)
            if self.headers.get("Authorization"):
                seen.append(f"auth:{self.headers['Authorization']}")
            if url.path != "/v1/batches/b1/trajectories":
                self._send(404, {"error": {"status": 404, "code": "not_found", "message": "no batch"}})
                return
            query = parse_qs(url.query)
            offset, limit = int(query["offset"][0]), int(query["limit"][0])
            items = [
                {
                    "index": i,
                    "trajectory": {
                        "fps": t.fps,
                        "joint_names": list(t.joint_names),
                        "root_pos": t.root_pos.tolist(),
                        "root_quat": t.root_quat.tolist(),
                        "joint_pos": t.joint_pos.tolist(),
                        "hand_state": None,
                        "text": t.text,
                    },
                    "instance": INSTANCE,
                    "filters": [{"name": "root_height", "passed": True, "value": 0.7, "threshold": 0.5}],
                }
                for i, t in enumerate(clips)
            ][offset : offset + 1]  # one per page, whatever the limit: the client must follow next_offset
            nxt = offset + 1 if offset + 1 < len(clips) else None
            body = {"batch": "b1", "offset": offset, "limit": limit, "total": len(clips), "next_offset": nxt}
            self._send(200, body | {"items": items})

        def _send(self, status: int, obj: object) -> None:
            data = json.dumps(obj).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: object) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", seen
    httpd.shutdown()


def test_fetches_pages_and_caches(server: tuple[str, list[str]], reference_dir: Path, tmp_path: Path) -> None:
    url, seen = server
    out = fetch_batch(url, "b1", tmp_path)
    got = load_trajectories(out)
    want = [RobotTrajectory.load(p) for p in sorted(reference_dir.glob("*.npz"))]
    assert len(got) == 2
    np.testing.assert_allclose(got[1].joint_pos, want[1].joint_pos)
    assert got[0].meta["task"]["task"] == "punch"
    calls = len(seen)
    assert fetch_batch(url, "b1", tmp_path) == out and len(seen) == calls  # cached by batch id
    bank = ReferenceBank.from_trajectories(got, 50.0)
    assert bank.tasks[0] is not None and bank.tasks[0].events["contact"] == 60


def test_unknown_batch_and_unreachable_server(server: tuple[str, list[str]], tmp_path: Path) -> None:
    url, _ = server
    with pytest.raises(InvalidInput, match="no batch"):
        fetch_batch(url, "nope", tmp_path)
    with pytest.raises(InvalidInput, match="unreachable"):
        fetch_batch("http://127.0.0.1:9", "b1", tmp_path / "x", timeout_s=2.0)
    with pytest.raises(InvalidInput):
        fetch_batch(url, "../etc", tmp_path)


def test_sends_the_read_token(server: tuple[str, list[str]], tmp_path: Path) -> None:
    url, seen = server
    fetch_batch(url, "b1", tmp_path, token="read-token-0123456789")
    assert "auth:Bearer read-token-0123456789" in seen
