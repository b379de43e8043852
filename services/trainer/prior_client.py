"""Pull a reference batch from the prior server over HTTP, cached by batch id.

Contract (the prior server's batches API)::

    GET {prior_url}/v1/batches/{id}/trajectories?page=N  ->
        {"trajectories": [item, ...], "next_page": N + 1 | null}

where an item is either ``{"name": str, "npz_base64": str}`` (a RobotTrajectory file) or the
RobotTrajectory fields as JSON (``fps``, ``root_pos``, ``root_quat``, ``joint_pos``, optional
``hand_state``, ``object_pose``, ``text``, ``source``, ``meta``). The batch is written, file by
file, into ``$DREAMCTL_HOME/batches/<id>/`` and a ``COMPLETE`` marker; a complete cache is reused.
"""

from __future__ import annotations

import base64
import logging
import tempfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from protos.errors import InvalidInput
from protos.trajectory import RobotTrajectory
from services.common.artifacts import atomic_write_bytes, validate_artifact_id

__all__ = ["fetch_batch"]

logger = logging.getLogger(__name__)

MAX_PAGES = 10_000
"""Guard against a server that never ends its pagination."""


def _trajectory(item: dict[str, Any], where: str) -> bytes:
    if "npz_base64" in item:
        try:
            data = base64.b64decode(item["npz_base64"], validate=True)
        except ValueError:
            raise InvalidInput(where, "npz_base64 is not base64") from None
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "t.npz"
            path.write_bytes(data)
            RobotTrajectory.load(path)  # validates the schema
        return data
    fields: dict[str, Any] = {k: item[k] for k in ("text", "source", "meta") if k in item}
    arrays: dict[str, Any] = {
        k: np.asarray(item[k], dtype=np.float64) for k in ("root_pos", "root_quat", "joint_pos")
    }
    for k in ("hand_state", "object_pose"):
        if item.get(k) is not None:
            arrays[k] = np.asarray(item[k], dtype=np.float64)
    try:
        traj = RobotTrajectory(fps=float(item["fps"]), **arrays, **fields)
    except KeyError as exc:
        raise InvalidInput(where, f"trajectory lacks {exc}") from None
    with tempfile.TemporaryDirectory() as tmp:
        return traj.save(Path(tmp) / "t.npz").read_bytes()


def fetch_batch(prior_url: str, batch_id: str, cache_root: Path, timeout_s: float = 30.0) -> Path:
    """Download batch ``batch_id`` into ``cache_root/<batch_id>/`` (or reuse it); returns the directory.

    Raises:
        InvalidInput: Unknown batch (404), a malformed page or trajectory, or an unreachable server.
    """
    validate_artifact_id(batch_id, "batch_id")
    out = cache_root / batch_id
    if (out / "COMPLETE").is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    count, page = 0, 0
    with httpx.Client(base_url=prior_url.rstrip("/"), timeout=timeout_s) as client:
        for _ in range(MAX_PAGES):
            try:
                resp = client.get(f"/v1/batches/{batch_id}/trajectories", params={"page": page})
            except httpx.HTTPError as exc:
                raise InvalidInput("batch_id", f"prior server {prior_url} unreachable: {exc}") from None
            if resp.status_code == 404:
                raise InvalidInput("batch_id", f"the prior server has no batch {batch_id!r}")
            if resp.status_code >= 400:
                raise InvalidInput("batch_id", f"prior server answered {resp.status_code}: {resp.text[:200]}")
            body = resp.json()
            items = body.get("trajectories")
            if not isinstance(items, list):
                raise InvalidInput("batch_id", f"page {page} of batch {batch_id} has no trajectories list")
            for item in items:
                data = _trajectory(item, f"batch_id.page{page}.{count}")
                atomic_write_bytes(out / f"{count:05d}.npz", data)
                count += 1
            nxt = body.get("next_page")
            if nxt is None:
                break
            page = int(nxt)
    if count == 0:
        raise InvalidInput("batch_id", f"batch {batch_id} holds no trajectories")
    (out / "COMPLETE").write_text(f"{count}\n")
    logger.info("fetched batch %s: %d trajectories into %s", batch_id, count, out)
    return out
