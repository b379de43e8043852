"""``st run --checks all`` over the gateway's OpenAPI document (``tests/openapi_fuzz.py``).

A real uvicorn server on a free port running the gateway app (its lifespan runs the control loop
on an isolated Zenoh session, no robot attached), an exported policy as artifact ``job-7``, both
tokens set.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from protos.policy import PolicyFormat
from services.robot_gateway.app import create_gateway_app
from services.robot_gateway.config import GatewaySettings
from tests.openapi_fuzz import READ_TOKEN, TOKEN, run_schemathesis, serve


def test_schemathesis_finds_nothing(
    tmp_path: Path, robot_id: str, exported_policy: dict[PolicyFormat, Path]
) -> None:
    home = tmp_path / "home"
    shutil.copytree(exported_policy["torchscript"].parent, home / "policies" / "job-7")
    settings = GatewaySettings(
        robot_id=robot_id,
        home=home,
        data_roots=[exported_policy["torchscript"].parent],
        api_token=TOKEN,
        api_read_token=READ_TOKEN,
    )
    with serve(create_gateway_app(settings)) as url:
        run_schemathesis(
            url,
            tmp_path,
            semantic_422={
                "POST /v1/policies": "exactly one of artifact_id, path, upload; the artifact or "
                "file must exist under the home or the data roots; an upload must decode and fit "
                "the robot",
                "POST /v1/control/start": "a task command must fit the loaded policy's trained "
                "range (checked against the policy, not expressible in the schema)",
            },
        )
