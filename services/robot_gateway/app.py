"""HTTP routes of the robot gateway (``/v1/policies``, ``/v1/control/*``, ``/v1/status``).

Mutating routes need ``Authorization: Bearer $DREAMCTL_API_TOKEN`` when the token is set (the
shared app shell enforces it). Routes call the gateway; they hold no control logic.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from typing import Annotated

import zenoh
from fastapi import APIRouter, Depends, FastAPI, Request
from starlette.exceptions import HTTPException

from protos.api_gateway import ControlResponse, GatewayStatus, PolicyInfo, PolicyLoadRequest, StartRequest
from services.common.app import create_app, metrics_registry, settings_dependency
from services.common.settings import public_path
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.gateway import Gateway, GatewayConflict
from services.robot_gateway.service import GatewayCollector, open_gateway, resolve_policy_request

__all__ = ["create_gateway_app"]


def get_gateway(request: Request) -> Gateway:
    """The app's gateway."""
    gateway: Gateway = request.app.state.gateway
    return gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]
SettingsDep = Annotated[GatewaySettings, Depends(settings_dependency(GatewaySettings))]


def _conflict(exc: GatewayConflict) -> HTTPException:
    return HTTPException(409, {"message": str(exc), "code": "conflict"})  # type: ignore[arg-type]


policies = APIRouter(prefix="/policies", tags=["policies"])
control = APIRouter(prefix="/control", tags=["control"])
status = APIRouter(tags=["status"])


@policies.post("", responses={409: {"description": "The loop is active"}})
def load_policy(body: PolicyLoadRequest, gateway: GatewayDep, settings: SettingsDep) -> PolicyInfo:
    """Load a policy by artifact id, by path, or from an inline upload; refuse a mismatched one.

    An upload is checked against the robot before it is stored: a refused one leaves no files.
    """
    path = resolve_policy_request(body, settings, check=gateway.check_policy)
    try:
        info = gateway.load_policy(path)
    except GatewayConflict as exc:
        raise _conflict(exc) from None
    return info.model_copy(update={"metadata_path": public_path(settings, info.metadata_path)})


@control.post(
    "/start",
    responses={
        409: {"description": "No policy, already active, or no fresh state"},
        422: {"description": "The task command does not fit the policy (field named)"},
    },
)
def start(gateway: GatewayDep, body: StartRequest | None = None) -> ControlResponse:
    """Validate the task command, publish it to the robot side, ramp in to the default pose, run."""
    try:
        return ControlResponse(mode=gateway.start(body.command if body is not None else None))
    except GatewayConflict as exc:
        raise _conflict(exc) from None


@control.post("/stop")
def stop(gateway: GatewayDep) -> ControlResponse:
    """Ramp out into damping."""
    return ControlResponse(mode=gateway.stop())


@control.post("/estop")
def estop(gateway: GatewayDep, request: Request) -> ControlResponse:
    """Damping now."""
    client = request.client.host if request.client else "unknown"
    return ControlResponse(mode=gateway.estop(f"http:{client}"))


@control.post("/reset")
def reset(gateway: GatewayDep, request: Request) -> ControlResponse:
    """Clear the e-stop latch (here and on the robot side); the mode stays damping until a start."""
    client = request.client.host if request.client else "unknown"
    return ControlResponse(mode=gateway.reset(f"http:{client}"))


@status.get("/status")
def get_status(gateway: GatewayDep) -> GatewayStatus:
    """Mode, loop rate, jitter, overruns, state age, decode errors and safety events."""
    return gateway.status()


def create_gateway_app(settings: GatewaySettings, session: zenoh.Session | None = None) -> FastAPI:
    """The gateway's FastAPI app; its lifespan runs the control loop.

    Args:
        settings: Gateway settings.
        session: An open Zenoh session to use (default: one opened from ``settings``).
    """

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with open_gateway(settings, session) as gateway:
            app.state.gateway = gateway
            metrics_registry(app).register(GatewayCollector(gateway))
            yield

    def ready() -> bool:
        gateway = getattr(app.state, "gateway", None)
        return gateway is not None and gateway.alive()

    app = create_app("gateway", settings, [policies, control, status], readiness=ready, lifespan=lifespan)
    return app
