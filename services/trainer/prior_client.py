"""Pull a finished reference batch from the prior server over HTTP, cached by batch id.

The prior server's contract (``protos/api_prior.py`` on the prior-server branch)::

    GET {prior_url}/v1/batches/{id}/trajectories?offset=O&limit=L  ->  TrajectoryPage
        {"batch", "offset", "limit", "total", "next_offset": int | null,
         "items": [{"index", "trajectory": {fps, joint_names, root_pos, root_quat, joint_pos,
                                            hand_state?, text}, "instance": {...}, "filters": [...]}]}

Each item is written as a RobotTrajectory file ``$DREAMCTL_HOME/batches/<id>/NNNNNN.npz`` with
its task instance in ``meta["task"]`` (what the trainer's tasks place their scenes from), then a
``COMPLETE`` marker; a complete cache is reused. Kept small and isolated on purpose: this is the
only module that knows the prior's wire format.
"""

from __future__ import annotations

import logging
from pathlib import Path

import httpx

from protos.api_prior import batch_item_trajectory as trajectory_of_item
from protos.errors import InvalidInput
from services.common.artifacts import validate_artifact_id

__all__ = ["PAGE_LIMIT", "fetch_batch", "trajectory_of_item"]

logger = logging.getLogger(__name__)

PAGE_LIMIT = 64
"""Trajectories per page request."""
MAX_PAGES = 10_000
"""Guard against a server whose pagination never ends."""


def fetch_batch(
    prior_url: str, batch_id: str, cache_root: Path, timeout_s: float = 30.0, token: str | None = None
) -> Path:
    """Download batch ``batch_id`` into ``cache_root/<batch_id>/`` (or reuse it); returns the directory.

    ``token`` is sent as ``Authorization: Bearer <token>`` (a prior with ``DREAMCTL_API_READ_TOKEN``
    set answers reads of its batches only with it).

    Raises:
        InvalidInput: Unknown (404) or unfinished batch, a malformed page, or an unreachable server.
    """
    validate_artifact_id(batch_id, "batch_id")
    out = cache_root / batch_id
    if (out / "COMPLETE").is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    count, offset = 0, 0
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=prior_url.rstrip("/"), timeout=timeout_s, headers=headers) as client:
        for _ in range(MAX_PAGES):
            try:
                resp = client.get(
                    f"/v1/batches/{batch_id}/trajectories", params={"offset": offset, "limit": PAGE_LIMIT}
                )
            except httpx.HTTPError as exc:
                raise InvalidInput("batch_id", f"prior server {prior_url} unreachable: {exc}") from None
            if resp.status_code == 404:
                raise InvalidInput("batch_id", f"the prior server has no batch {batch_id!r}")
            if resp.status_code >= 400:
                raise InvalidInput(
                    "batch_id",
                    f"prior server answered {resp.status_code} for batch {batch_id}: {resp.text[:300]}",
                )
            page = resp.json()
            items = page.get("items") if isinstance(page, dict) else None
            if not isinstance(items, list):
                raise InvalidInput(
                    "batch_id", f"page at offset {offset} of batch {batch_id} has no items list"
                )
            for item in items:
                trajectory_of_item(item, f"batch_id.items.{count}").save(out / f"{count:06d}.npz")
                count += 1
            nxt = page.get("next_offset")
            if nxt is None:
                break
            offset = int(nxt)
    if count == 0:
        raise InvalidInput("batch_id", f"batch {batch_id} holds no trajectories")
    (out / "COMPLETE").write_text(f"{count}\n")
    logger.info("fetched batch %s: %d trajectories into %s", batch_id, count, out)
    return out
