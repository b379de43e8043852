"""Wiring of the gateway service: Zenoh session from settings, policy requests, Prometheus metrics."""

from __future__ import annotations

import base64
import binascii
import contextlib
import hashlib
import json
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import zenoh
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from protos.api_gateway import PolicyLoadRequest
from protos.errors import InvalidInput
from protos.policy import METADATA_FILES
from services.common.artifacts import ArtifactKind, ArtifactStore
from services.common.settings import resolve_data_path
from services.common.zenoh_auth import Identity, ensure_credentials
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.gateway import Gateway
from services.robot_gateway.recording import Recorder
from services.robot_gateway.scheduler import set_realtime
from services.robot_gateway.zenoh_io import link_config, open_session

__all__ = ["GatewayCollector", "open_gateway", "resolve_policy_request", "session_from_settings"]

logger = logging.getLogger(__name__)

_POLICY_FILE = {"torchscript": "policy.pt", "onnx": "policy.onnx"}


def session_from_settings(settings: GatewaySettings, identity: Identity = "gateway") -> zenoh.Session:
    """Open a Zenoh session of the robot link from the gateway's settings.

    Authenticated as ``identity`` (the gateway; ``operator`` for the e-stop and reset CLIs) with
    the credentials of ``settings.zenoh_credentials_dir`` and the gateway ACL, unless
    ``settings.zenoh_insecure`` (logged at WARNING).
    """
    password = settings.zenoh_password.get_secret_value() if settings.zenoh_password else None
    credentials = None if settings.zenoh_insecure else ensure_credentials(settings.zenoh_credentials_dir)
    config = link_config(
        identity,
        credentials,
        listen=settings.zenoh_listen,
        connect=settings.zenoh_connect,
        base_file=settings.zenoh_config,
        multicast=settings.zenoh_multicast,
        user=settings.zenoh_user if identity == "gateway" else None,
        password=password if identity == "gateway" else None,
    )
    return open_session(config)


@contextlib.contextmanager
def open_gateway(settings: GatewaySettings, session: zenoh.Session | None = None) -> Iterator[Gateway]:
    """A running gateway (loop started, startup policy loaded); closed on exit.

    Args:
        settings: Gateway settings.
        session: Use this session instead of opening one (it is then left open).
    """
    own = session is None
    if own:  # before the session: Zenoh's threads inherit the policy
        set_realtime(settings.realtime_priority)
    session = session or session_from_settings(settings)
    recorder = None
    if settings.record is not None:
        recorder = Recorder(
            settings.record, {"robot_id": settings.robot_id, "control_hz": settings.control_hz}
        )
    gateway = Gateway(settings, session, recorder=recorder)
    try:
        if settings.policy is not None:
            gateway.load_policy(settings.policy)
        gateway.start_loop()
        yield gateway
    finally:
        gateway.close()
        if own:
            session.close()


def _store_upload(request: PolicyLoadRequest, store: ArtifactStore, check: Callable[[Path], object]) -> Path:
    """Store an inline policy as ``policies/upload-<hash>/`` once ``check`` accepted it.

    The id hashes the policy file and its metadata, so an upload with other metadata is another
    artifact. The files are checked in the staging directory: a rejected upload leaves nothing.
    """
    upload = request.upload
    assert upload is not None
    try:
        data = base64.b64decode(upload.data_base64, validate=True)
    except (binascii.Error, ValueError):
        raise InvalidInput("upload.data_base64", "is not valid base64") from None
    fmt = upload.metadata.format
    meta = upload.metadata.model_copy(update={"policy_file": _POLICY_FILE[fmt]})
    digest = hashlib.sha256(data)
    digest.update(json.dumps(meta.model_dump(mode="json", by_alias=True), sort_keys=True).encode())
    artifact_id = f"upload-{digest.hexdigest()[:16]}"
    if not store.exists(ArtifactKind.POLICIES, artifact_id):
        with store.staging(ArtifactKind.POLICIES, artifact_id) as tmp:  # removed if check raises
            (tmp / _POLICY_FILE[fmt]).write_bytes(data)
            meta.save(tmp / METADATA_FILES[fmt])
            check(tmp / METADATA_FILES[fmt])
    return store.path(ArtifactKind.POLICIES, artifact_id) / METADATA_FILES[fmt]


def resolve_policy_request(
    request: PolicyLoadRequest, settings: GatewaySettings, check: Callable[[Path], object] | None = None
) -> Path:
    """The metadata file (or artifact directory) a ``POST /v1/policies`` body names.

    Args:
        request: The body.
        settings: Gateway settings (home, data roots).
        check: Validates an uploaded policy before it is stored (raises ``InvalidInput``), e.g.
            ``policy_runner.load_policy`` against the robot; None stores it unchecked.

    Raises:
        InvalidInput: Unknown artifact, a path outside the data roots, bad base64, or an upload
            ``check`` refused (then nothing is stored).
    """
    store = ArtifactStore.from_settings(settings)
    if request.artifact_id is not None:
        path = store.path(ArtifactKind.POLICIES, request.artifact_id)
        if not path.exists():
            raise InvalidInput("artifact_id", f"no policy artifact {request.artifact_id!r}")
        return path
    if request.path is not None:
        return resolve_data_path(settings, request.path, "path")
    return _store_upload(request, store, check or (lambda _: None))


class GatewayCollector(Collector):
    """Prometheus view of :meth:`Gateway.status`, read at scrape time."""

    def __init__(self, gateway: Gateway) -> None:
        """Expose ``gateway``'s status."""
        self.gateway = gateway

    def collect(self) -> Iterator[GaugeMetricFamily | CounterMetricFamily]:
        """Yield the gateway's metrics."""
        status = self.gateway.status()
        mode = GaugeMetricFamily("dreamctl_gateway_mode", "1 for the current control mode.", labels=["mode"])
        for name in ("idle", "ramp_in", "running", "ramp_out", "damping"):
            mode.add_metric([name], 1.0 if status.mode == name else 0.0)
        yield mode
        yield GaugeMetricFamily("dreamctl_gateway_loop_hz", "Measured control rate.", value=status.loop_hz)
        jitter = GaugeMetricFamily("dreamctl_gateway_jitter_ms", "Wake-up lateness.", labels=["quantile"])
        jitter.add_metric(["0.5"], status.jitter_p50_ms)
        jitter.add_metric(["0.99"], status.jitter_p99_ms)
        yield jitter
        yield CounterMetricFamily("dreamctl_gateway_overruns", "Overrun periods.", value=status.overruns)
        yield CounterMetricFamily("dreamctl_gateway_commands", "Commands sent.", value=status.commands_sent)
        yield CounterMetricFamily(
            "dreamctl_gateway_states_missed", "States lost.", value=status.states_missed
        )
        errors = CounterMetricFamily("dreamctl_gateway_decode_errors", "Rejected payloads.", labels=["kind"])
        for kind, count in status.decode_errors.items():
            errors.add_metric([kind], count)
        yield errors
