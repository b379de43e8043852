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

from protos.api_prior import NPZ_MEDIA_TYPE, PageInfo, encode_page_npz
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


def replace_meta(t: RobotTrajectory, meta: dict[str, Any]) -> RobotTrajectory:
    return RobotTrajectory(
        fps=t.fps, root_pos=t.root_pos, root_quat=t.root_quat, joint_pos=t.joint_pos, text=t.text, meta=meta
    )


@pytest.fixture
def server(reference_dir: Path) -> Iterator[tuple[str, list[str]]]:
    clips = [RobotTrajectory.load(p) for p in sorted(reference_dir.glob("*.npz"))]
    seen: list[str] = []

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            url = urlparse(self.path)
            seen.append(self.path)
            if url.path == "/v1/batches/bad/trajectories":
                self._raw(200, b"not an npz", NPZ_MEDIA_TYPE)
                return

            if self.headers.get("Authorization"):
                seen.append(f"auth:{self.headers['Authorization']}")
            if url.path != "/v1/batches/b1/trajectories":
                self._send(404, {"error": {"status": 404, "code": "not_found", "message": "no batch"}})
                return
            query = parse_qs(url.query)
            offset, limit = int(query["offset"][0]), int(query["limit"][0])
            filters = [{"name": "root_height", "passed": True, "value": 0.7, "threshold": 0.5}]
            rows = [
                (i, replace_meta(t, {"task": INSTANCE, "filters": filters})) for i, t in enumerate(clips)
            ][offset : offset + 1]  # one per page, whatever the limit: the client must follow next_offset
            nxt = offset + 1 if offset + 1 < len(clips) else None
            page = PageInfo(batch="b1", offset=offset, limit=limit, total=len(clips), next_offset=nxt)
            assert self.headers["Accept"] == NPZ_MEDIA_TYPE  # arrays travel as npz, not JSON lists
            self._raw(200, encode_page_npz(page, rows), NPZ_MEDIA_TYPE)

        def _raw(self, status: int, data: bytes, media: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", media)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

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
    with pytest.raises(InvalidInput, match="malformed npz page") as err:
        fetch_batch(url, "bad", tmp_path)
    assert err.value.field == "batch_id.pages.0"


def test_sends_the_read_token(server: tuple[str, list[str]], tmp_path: Path) -> None:
    url, seen = server
    fetch_batch(url, "b1", tmp_path, token="read-token-0123456789")
    assert "auth:Bearer read-token-0123456789" in seen
