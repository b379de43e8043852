"""The prior server's browser page at ``/``: prompt, constraints, sample, watch the G1 move in 3D.

Files: ``web/index.html`` (the page; the server fills in ``__DREAMCTL_CONFIG__`` with the facts the
script needs, taken from ``protos``), ``web/static/`` (script and style, at ``/static/web/``) and
three.js from the npm registry, installed into ``web/node_modules/`` by ``scripts/install.sh``
(``npm ci``, pinned by ``web/package-lock.json``) and served at ``/static/three/`` — no CDN.
Without it the page still loads and says that three.js is missing.

The page draws the robot from ``robot_router``: ``GET /v1/robot`` (the G1's body tree, joints and
visual meshes, ``protos.api_robot.RobotDescription``, from ``services.prior.api.robot_model``) and
``GET /v1/robot/meshes/{file}`` (the STL files of that model, and only those). Both carry a strong
ETag of their content and answer ``304`` to a matching ``If-None-Match``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, FastAPI, HTTPException, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

from protos.api import ErrorBody
from protos.api_robot import RobotDescription
from protos.embodiment import FEATURE_KEYPOINT_NAMES, SMPL_PARENTS
from protos.motion import FEATURE_FPS, MAX_FRAMES
from services.prior.api.robot_model import MESH_FILE_PATTERN, g1_robot

__all__ = ["STL_MEDIA_TYPE", "THREE_DIR", "WEB_DIR", "mount_web", "page_config", "robot_router"]

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
"""The page's files."""
THREE_DIR = WEB_DIR / "node_modules" / "three"
"""three.js as npm installed it."""
STL_MEDIA_TYPE = "model/stl"
"""IANA media type of STL files (RFC registration ``model/stl``)."""
_CACHE_CONTROL = "public, no-cache"
"""Let browsers keep the robot files but revalidate them (a cheap 304) on each page load."""

robot_router = APIRouter(prefix="/robot", tags=["robot"])
"""``GET /v1/robot`` and ``GET /v1/robot/meshes/{file}`` (mounted under ``/v1`` by ``create_app``)."""


def _not_modified(request: Request, etag: str) -> bool:
    tags = [t.strip().removeprefix("W/") for t in request.headers.get("if-none-match", "").split(",")]
    return etag in tags or "*" in tags


@robot_router.get("", response_model=RobotDescription, responses={304: {"description": "Not Modified"}})
def get_robot(request: Request) -> Response:
    """The G1's body tree, hinge joints (``JOINT_NAMES`` order) and visual meshes."""
    robot = g1_robot()
    headers = {"ETag": robot.etag, "Cache-Control": _CACHE_CONTROL}
    if _not_modified(request, robot.etag):
        return Response(status_code=304, headers=headers)
    return Response(robot.body, media_type="application/json", headers=headers)


@robot_router.get(
    "/meshes/{file}",
    response_class=FileResponse,
    responses={
        200: {"content": {STL_MEDIA_TYPE: {}}},
        304: {"description": "Not Modified"},
        404: {"model": ErrorBody, "description": "Not a mesh of the model"},
    },
)
def get_robot_mesh(
    request: Request, file: Annotated[str, PathParam(pattern=MESH_FILE_PATTERN, max_length=104)]
) -> Response:
    """One STL file named by ``GET /v1/robot`` (binary STL, as the model package ships it)."""
    robot = g1_robot()
    if file not in robot.mesh_files:
        raise HTTPException(
            404,
            {"message": f"no mesh file {file!r} in the robot model", "code": "not_found", "field": "file"},
        )
    etag = robot.mesh_etag(file)
    headers = {"ETag": etag, "Cache-Control": _CACHE_CONTROL}
    if _not_modified(request, etag):
        return Response(status_code=304, headers=headers)
    return FileResponse(robot.mesh_files[file], media_type=STL_MEDIA_TYPE, headers=headers)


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
