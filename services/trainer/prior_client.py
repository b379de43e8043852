"""Pull a finished reference batch from the prior server over HTTP, cached by batch id.

The prior server's contract (``protos/api_prior.py``)::

    GET {prior_url}/v1/batches/{id}/trajectories?offset=O&limit=L
        Accept: application/x-npz  ->  one npz page (PAGE_NPZ_SCHEMA), read by
                                       protos.api_prior.decode_page_npz into PageInfo + trajectories

Arrays travel as arrays (npz, no JSON lists of floats, no pickle). Each trajectory is written as
a RobotTrajectory file ``$DREAMCTL_HOME/batches/<id>/NNNNNN.npz`` with its task instance in
``meta["task"]`` (what the trainer's tasks place their scenes from), then a ``COMPLETE`` marker;
a complete cache is reused. This is the only trainer module that talks to the prior.
"""

from __future__ import annotations

import logging
from pathlib import Path

import httpx

from protos.api_prior import NPZ_MEDIA_TYPE, batch_item_trajectory, decode_page_npz
from protos.errors import InvalidInput
from services.common.artifacts import validate_artifact_id

__all__ = ["PAGE_LIMIT", "fetch_batch", "trajectory_of_item"]

trajectory_of_item = batch_item_trajectory
"""A JSON page item as a RobotTrajectory (``protos.api_prior.batch_item_trajectory``)."""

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
                    f"/v1/batches/{batch_id}/trajectories",
                    params={"offset": offset, "limit": PAGE_LIMIT},
                    headers={"Accept": NPZ_MEDIA_TYPE},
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
            page, trajectories = decode_page_npz(resp.content, f"batch_id.pages.{offset}")
            if page.batch != batch_id or page.offset != offset:
                raise InvalidInput(
                    "batch_id",
                    f"asked for batch {batch_id} at offset {offset}, got {page.batch} at {page.offset}",
                )
            for traj in trajectories:
                traj.save(out / f"{count:06d}.npz")
                count += 1
            if page.next_offset is None:
                break
            offset = page.next_offset
    if count == 0:
        raise InvalidInput("batch_id", f"batch {batch_id} holds no trajectories")
    (out / "COMPLETE").write_text(f"{count}\n")
    logger.info("fetched batch %s: %d trajectories into %s", batch_id, count, out)
    return out
