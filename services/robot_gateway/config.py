"""Settings of the robot gateway; its own fields read ``DREAMCTL_GATEWAY_*`` (docs/gateway.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from protos.embodiment import TARGET_SOFT_LIMIT_FACTOR, TARGET_SPEED_FACTOR
from protos.policy import CONTROL_HZ
from protos.robot import check_robot_id
from services.common.settings import CommonSettings
from services.common.zenoh_auth import zenoh_credentials_dir

__all__ = ["GatewaySettings"]


class GatewaySettings(CommonSettings):
    """Settings of ``dreamctl gateway`` / ``dreamctl serve gateway``.

    Every field reads ``DREAMCTL_GATEWAY_<FIELD>``; lists (endpoints) are comma-separated.
    """

    model_config = SettingsConfigDict(env_prefix="DREAMCTL_GATEWAY_")

    robot_id: str = "g1"
    """Robot to control: keys ``dreamctl/robot/{robot_id}/*``."""
    host: str = "127.0.0.1"
    """HTTP bind address."""
    port: int = Field(default=8040, ge=0, le=65535)
    """HTTP port."""

    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Zenoh endpoints to connect to, e.g. ``tcp/127.0.0.1:7447`` (the router or the robot)."""
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Zenoh endpoints to listen on (peer mode)."""
    zenoh_config: Path | None = None
    """A Zenoh JSON5 config file (TLS, ...) used as the base; endpoints, auth and ACL override it."""
    zenoh_insecure: bool = False
    """Run the robot link without authentication or ACL (logged at WARNING at every start).
    Off: the gateway presents the ``gateway`` identity, checks peers against the dictionary and
    enforces ``zenoh_io.gateway_acl`` (docs/operations.md "Zenoh security")."""
    zenoh_credentials: Path | None = None
    """Credentials directory (``services.common.zenoh_auth``); None: ``<home>/zenoh``, created
    with fresh random passwords on first start."""
    zenoh_user: str | None = None
    """Present this user instead of ``gateway`` (a router with its own dictionary, as in compose)."""
    zenoh_password: SecretStr | None = None
    """Password for ``zenoh_user``."""
    zenoh_multicast: bool = False
    """Multicast scouting; off by default so that only configured endpoints are used."""

    control_hz: float = Field(default=CONTROL_HZ, gt=0, le=1000)
    """Policy loop rate, Hz; a policy trained at another rate is refused (paper: 50 Hz)."""
    watchdog_periods: float = Field(default=3.0, gt=0)
    """State older than this many control periods ⇒ damping (issue 7 default: 3)."""
    max_seq_gap: int = Field(default=0, ge=0)
    """States allowed to go missing between two received ones before damping (0: any gap)."""
    ramp_in_s: float = Field(default=2.0, gt=0)
    """Time to move from the measured pose to the policy's default pose before control, s."""
    ramp_out_s: float = Field(default=1.0, gt=0)
    """Time to blend from the last command into damping on stop, s."""
    damping_kd: float = Field(default=8.0, gt=0)
    """kd of the damping command (kp = 0), N·m·s/rad: unitree_rl_gym's ``create_damping_cmd``."""
    tilt_limit_deg: float = Field(default=70.0, gt=0, lt=180)
    """Pelvis tilt from upright that counts as a fall ⇒ damping (mjlab ``bad_orientation``: 70°)."""
    soft_limit_factor: float = Field(default=TARGET_SOFT_LIMIT_FACTOR, gt=0, le=1)
    """Targets are clamped to this centred fraction of each joint's range (legged_gym: 0.9; the
    trainer's env clips to the same default, ``protos.embodiment.TARGET_SOFT_LIMIT_FACTOR``)."""
    max_target_speed_factor: float = Field(default=TARGET_SPEED_FACTOR, gt=0, le=1)
    """Per-step target change ≤ this × the URDF velocity limit × the period (the trainer's env
    applies the same step clamp)."""
    status_hz: float = Field(default=2.0, gt=0, le=50)
    """Rate of the JSON status on ``dreamctl/robot/{id}/status``, Hz."""
    phase_lock: bool = True
    """Shift the control grid so ticks fall just after a state arrives (cuts state→command latency)."""
    phase_margin_us: float = Field(default=300.0, ge=0)
    """Wake this long after the expected state arrival when phase-locked, µs."""
    spin_us: float = Field(default=200.0, ge=0)
    """Busy-wait this long before each deadline instead of sleeping (sleep overshoots ~60 µs)."""
    gil_switch_interval_us: float = Field(default=500.0, gt=0)
    """``sys.setswitchinterval`` for the process: how long another Python thread may hold the GIL
    while the loop waits for it (CPython's default 5 ms would be a quarter period of jitter)."""

    realtime_priority: int | None = Field(default=None, ge=1, le=99)
    """``SCHED_FIFO`` priority for the gateway process (None: the default policy); needs root."""
    stats_window: int = Field(default=3000, ge=10)
    """Samples kept for the jitter/compute percentiles (3000 = 60 s at 50 Hz)."""

    policy: Path | None = None
    """Metadata file (or policy artifact directory) to load at start-up."""
    record: Path | None = None
    """Write a state/command recording of the session here (``.dcrec``)."""

    @field_validator("robot_id")
    @classmethod
    def _robot_id(cls, value: str) -> str:
        return check_robot_id(value)

    @field_validator("zenoh_connect", "zenoh_listen", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @model_validator(mode="after")
    def _auth_pair(self) -> GatewaySettings:
        if (self.zenoh_user is None) != (self.zenoh_password is None):
            raise ValueError("zenoh_user and zenoh_password must be set together")
        return self

    @property
    def zenoh_credentials_dir(self) -> Path:
        """The credentials directory in use (``zenoh_credentials`` or ``<home>/zenoh``)."""
        return self.zenoh_credentials or zenoh_credentials_dir(self.home)

    @property
    def period_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_hz
