"""The prior batch client against a real HTTP server speaking the assumed batches contract."""

from __future__ import annotations

import base64
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import numpy as np
import pytest

from protos.errors import InvalidInput
from protos.trajectory import RobotTrajectory
from services.trainer.prior_client import fetch_batch


@pytest.fixture
def server(reference_dir: Path) -> Iterator[tuple[str, list[str]]]:
    files = sorted(reference_dir.glob("*.npz"))
    seen: list[str] = []

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            url = urlparse(self.path)
            seen.append(self.path)
            if url.path != "/v1/batches/b1/trajectories":
                self.send_response(404)
                self.end_headers()
                return
            page = int(parse_qs(url.query).get("page", ["0"])[0])
            if page == 0:  # a file, base64
                data = base64.b64encode(files[0].read_bytes()).decode()
                items = [{"name": files[0].name, "npz_base64": data}]
            else:  # the fields as JSON
                t = RobotTrajectory.load(files[1])
                items = [
                    {
                        "fps": t.fps,
                        "root_pos": t.root_pos.tolist(),
                        "root_quat": t.root_quat.tolist(),
                        "joint_pos": t.joint_pos.tolist(),
                        "text": t.text,
                    }
                ]
            body = json.dumps({"trajectories": items, "next_page": 1 if page == 0 else None}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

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
    got = [RobotTrajectory.load(p) for p in sorted(out.glob("*.npz"))]
    want = [RobotTrajectory.load(p) for p in sorted(reference_dir.glob("*.npz"))]
    assert len(got) == 2
    np.testing.assert_allclose(got[0].joint_pos, want[0].joint_pos)
    np.testing.assert_allclose(got[1].root_pos, want[1].root_pos)
    calls = len(seen)
    assert fetch_batch(url, "b1", tmp_path) == out and len(seen) == calls  # cached by batch id


def test_unknown_batch_and_unreachable_server(server: tuple[str, list[str]], tmp_path: Path) -> None:
    url, _ = server
    with pytest.raises(InvalidInput, match="no batch"):
        fetch_batch(url, "nope", tmp_path)
    with pytest.raises(InvalidInput, match="unreachable"):
        fetch_batch("http://127.0.0.1:9", "b1", tmp_path / "x", timeout_s=2.0)
    with pytest.raises(InvalidInput):
        fetch_batch(url, "../etc", tmp_path)
