"""The prior server's browser page at ``/``: prompt, constraints, sample, watch the G1's keypoints in 3D.

Files: ``web/index.html`` (the page; the server fills in ``__DREAMCTL_CONFIG__`` with the facts the
script needs, taken from ``protos``), ``web/static/`` (script and style, at ``/static/web/``) and
three.js from the npm registry, installed into ``web/node_modules/`` by ``scripts/install.sh``
(``npm ci``, pinned by ``web/package-lock.json``) and served at ``/static/three/`` — no CDN.
Without it the page still loads and says that three.js is missing.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from protos.embodiment import FEATURE_KEYPOINT_NAMES, SMPL_PARENTS
from protos.motion import FEATURE_FPS, MAX_FRAMES

__all__ = ["THREE_DIR", "WEB_DIR", "mount_web", "page_config"]

WEB_DIR = Path(__file__).with_name("web")
"""The page's files."""
THREE_DIR = WEB_DIR / "node_modules" / "three"
"""three.js as npm installed it."""


def page_config() -> dict:
    """What the page's script reads from ``#dreamctl-config``."""
    return {
        "keypoints": list(FEATURE_KEYPOINT_NAMES),
        "parents": list(SMPL_PARENTS),
        "fps": FEATURE_FPS,
        "max_length_s": MAX_FRAMES / FEATURE_FPS,
        "three": THREE_DIR.is_dir(),
    }


def mount_web(app: FastAPI) -> None:
    """Serve the page at ``/`` and its assets under ``/static/`` (GET only: no token needed)."""
    template = (WEB_DIR / "index.html").read_text()
    config = json.dumps(page_config()).replace("</", "<\\/")
    html = template.replace("__DREAMCTL_CONFIG__", config)
    if not THREE_DIR.is_dir():
        note = (
            '<p style="color:#b00020;padding:8px">three.js is not installed '
            f"(run: npm ci --prefix {WEB_DIR}); the 3D view is unavailable.</p>"
        )
        html = html.replace("<main>", note + "<main>", 1)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> HTMLResponse:
        return HTMLResponse(html)

    app.mount("/static/web", StaticFiles(directory=WEB_DIR / "static"), name="web")
    if THREE_DIR.is_dir():
        app.mount("/static/three", StaticFiles(directory=THREE_DIR), name="three")
