"""HTTP schemas of the robot gateway (``serve gateway``; routes in ``services/robot_gateway/app.py``).

- ``POST /v1/policies``: :class:`PolicyLoadRequest` (exactly one of an artifact id, a path under
  the data roots, or an upload) → :class:`PolicyInfo`;
- ``POST /v1/control/start`` (optional :class:`StartRequest`, the task command of an autonomous
  policy), ``…/stop``, ``…/estop``, ``…/reset`` → :class:`ControlResponse`;
- ``GET /v1/status`` → :class:`GatewayStatus` (mode, loop timing, safety events).

The Zenoh messages between gateway and robot are ``protos.robot``; the policy contract is
``protos.policy``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from protos.policy import PolicyFormat, PolicyMetadata
from protos.task_command import TaskCommand

__all__ = [
    "ControlResponse",
    "GatewayMode",
    "GatewayStatus",
    "PolicyInfo",
    "PolicyLoadRequest",
    "PolicyUpload",
    "SafetyEventInfo",
    "StartRequest",
]


GatewayMode = Literal["idle", "ramp_in", "running", "ramp_out", "damping"]
"""Control-loop modes of the gateway (docs/gateway.md has the state machine)."""


class SafetyEventInfo(BaseModel):
    """One safety-layer event, as reported in :class:`GatewayStatus`."""

    model_config = ConfigDict(extra="forbid")

    time_ns: int
    """Wall-clock time of the event, ns since the epoch."""
    kind: str
    """``stale_state``, ``seq_gap``, ``tilt``, ``estop``, ``soft_limit``, ``action_clamp``, ..."""
    detail: str = ""
    """Human-readable detail (which joint, how old, who pressed e-stop)."""
    mode_after: GatewayMode
    """The mode the gateway is in after handling the event."""


class GatewayStatus(BaseModel):
    """Body of ``GET /v1/status`` and the JSON published on ``dreamctl/robot/{id}/status``."""

    model_config = ConfigDict(extra="forbid")

    robot_id: str
    """The controlled robot."""
    mode: GatewayMode
    """Current control mode."""
    policy: str | None = None
    """``task (file)`` of the loaded policy, or None."""
    ticks: int = 0
    """Control periods executed since start-up."""
    loop_hz: float = 0.0
    """Measured control rate over the last 100 periods, Hz."""
    jitter_p50_ms: float = 0.0
    """Median wake-up lateness against the absolute deadline, ms."""
    jitter_p99_ms: float = 0.0
    """99th percentile wake-up lateness, ms."""
    compute_p99_ms: float = 0.0
    """99th percentile of the per-period work (observation, inference, publish), ms."""
    overruns: int = 0
    """Periods whose work ran past the next deadline (the missed deadlines are skipped)."""
    last_state_age_ms: float | None = None
    """Age of the newest state by the gateway's receive clock, ms; None before the first state."""
    last_state_seq: int = 0
    """``seq`` of the newest state."""
    commands_sent: int = 0
    """Commands published."""
    states_received: int = 0
    """Valid states received."""
    states_missed: int = 0
    """States lost in transit, from gaps in ``seq``."""
    state_outliers: int = 0
    """States dropped as lone ``seq`` outliers (a jump not confirmed by the next state)."""
    estop_latched: bool = False
    """An e-stop latched the gateway in damping: start is refused until an operator reset."""
    decode_errors: dict[str, int] = Field(default_factory=dict)
    """Rejected payloads by ``<kind>.<code>`` (``state.magic``, ``estop.size``, ...)."""
    safety_events: list[SafetyEventInfo] = Field(default_factory=list)
    """Most recent safety events, oldest first (per-tick clamps at most once a second)."""
    safety_counts: dict[str, int] = Field(default_factory=dict)
    """Safety events so far by kind, every clamp counted."""
    task_command: TaskCommand | None = None
    """The task command of the current (or last) run of a policy with a task interface; None
    before one, for other sources, and after a new policy is loaded."""
    episode_t_s: float | None = None
    """Episode clock of the policy: the t its next ``running`` tick observes, s (0 from a start
    until ``running`` begins, then +1/control_hz per tick); None without a ``clock`` term."""
    start_refusals: int = 0
    """Start requests on the Zenoh ``start`` key refused (malformed, invalid command, conflict)."""
    last_start_refusal: str | None = None
    """Why the newest refused Zenoh start request was refused (``field: reason``)."""


class PolicyUpload(BaseModel):
    """A policy sent inline: its metadata and the policy file, base64-encoded."""

    model_config = ConfigDict(extra="forbid")

    metadata: PolicyMetadata
    """The metadata (``policy_file`` names the file the data is stored as)."""
    data_base64: str = Field(min_length=1)
    """The policy file's bytes, standard base64."""


class PolicyLoadRequest(BaseModel):
    """Body of ``POST /v1/policies``: exactly one of ``artifact_id``, ``path``, ``upload``."""

    model_config = ConfigDict(extra="forbid")

    artifact_id: str | None = None
    """A trainer job's policy artifact: ``$DREAMCTL_HOME/policies/<artifact_id>/``."""
    path: str | None = None
    """A metadata file (or a policy artifact directory) under the data roots."""
    upload: PolicyUpload | None = None
    """The policy itself; checked against the robot, then stored as the artifact ``upload-<hash>``
    (SHA-256 prefix of the file and its metadata); a refused upload leaves nothing."""

    @model_validator(mode="after")
    def _exactly_one(self) -> PolicyLoadRequest:
        given = [n for n in ("artifact_id", "path", "upload") if getattr(self, n) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of artifact_id, path, upload (got {given or 'none'})")
        return self


class PolicyInfo(BaseModel):
    """The loaded policy, as returned by ``POST /v1/policies``."""

    task: str
    """Task name."""
    format: PolicyFormat
    """File format."""
    metadata_path: str
    """The metadata file loaded: absolute inside the gateway; in API answers relative to
    ``DREAMCTL_HOME`` (``policies/<id>/policy.pt.json``) or to the data root holding it."""
    sha256: str
    """Hash of the policy file."""
    obs_dim: int
    """Observation length."""
    action_dim: int
    """Action length."""
    runtime: str
    """Runtime executing it: ``torchscript``, ``onnxruntime`` or ``onnx-reference``."""


class ControlResponse(BaseModel):
    """Body returned by the control routes."""

    mode: GatewayMode
    """The gateway's mode after the request."""


class StartRequest(BaseModel):
    """Optional body of ``POST /v1/control/start``."""

    model_config = ConfigDict(extra="forbid")

    command: TaskCommand | None = None
    """The task command of an autonomous policy (its goal in the start frame), validated against
    the policy's ``task_command`` spec; None for a policy without one, or a replay."""
