"""Cyclone DDS participants, readers and writers for the Unitree topics (``cyclonedds`` on PyPI).

Raw paths (:meth:`DdsLink.raw_writer`, :meth:`DdsLink.raw_reader`) move already-serialised
samples (the CDR bytes ``unitree_map`` encodes with numpy) through the same ``cyclonedds`` C
layer its ``DataWriter.write`` / ``DataReader.take`` use, skipping the Python serializer, which
costs ~1 ms per ``LowState_`` (the topic and its type, hence discovery and matching with the
robot, are the same).

A :class:`DdsLink` is one participant on one DDS domain, optionally pinned to one network
interface (the G1's network is ``192.168.123.0/24`` on a wired interface; tests use ``lo``).
Without an interface, Cyclone's own configuration applies (``CYCLONEDDS_URI`` or its default).
Readers are best effort, keep-last (Unitree SDK2's subscriber QoS); writers use Cyclone's
default QoS, as the SDK's publishers do. Callbacks run on Cyclone's listener thread; an exception
in one is logged, never propagated.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, TypeVar

from cyclonedds._clayer import ddspy_take, ddspy_write
from cyclonedds.core import DDSException, InstanceState, Listener, SampleState, ViewState
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.internal import InvalidSample
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from protos.errors import InvalidInput

__all__ = ["MAX_DOMAIN_ID", "DdsLink", "RawWriter", "dds_config_xml"]

logger = logging.getLogger(__name__)

MAX_DOMAIN_ID = 232
"""Largest DDS domain id with the standard port mapping (7400 + 250·id must stay below 65536)."""

_T = TypeVar("_T", bound=IdlStruct)
_DOMAINS: dict[int, tuple[Domain, str]] = {}
"""Domains configured in this process (Cyclone allows one configuration per domain id and process)."""


def _configure(domain_id: int, config: str) -> None:
    known = _DOMAINS.get(domain_id)
    if known is None:
        _DOMAINS[domain_id] = (Domain(domain_id, config), config)
    elif known[1] != config:
        raise InvalidInput("dds_interface", f"domain {domain_id} is already configured differently here")


def dds_config_xml(interface: str) -> str:
    """A Cyclone config that uses only ``interface`` (``lo``: multicast forced on, so discovery works)."""
    if not interface or any(c in interface for c in "<>\"'&"):
        raise InvalidInput("dds_interface", f"{interface!r} is not a network interface name")
    multicast = "true" if interface == "lo" else "default"
    return (
        "<CycloneDDS><Domain id='any'><General><Interfaces>"
        f"<NetworkInterface name='{interface}' multicast='{multicast}'/>"
        "</Interfaces></General></Domain></CycloneDDS>"
    )


class DdsLink:
    """One DDS participant and the readers/writers declared on it."""

    def __init__(self, domain_id: int, interface: str | None = None) -> None:
        """Join ``domain_id`` (on ``interface`` only, if given).

        Raises:
            InvalidInput: A domain id outside 0..232 or a malformed interface name.
        """
        if not 0 <= domain_id <= MAX_DOMAIN_ID:
            raise InvalidInput("dds_domain", f"must be in 0..{MAX_DOMAIN_ID}, got {domain_id}")
        self.domain_id = domain_id
        self.interface = interface
        if interface:
            _configure(domain_id, dds_config_xml(interface))
        self.participant = DomainParticipant(domain_id)
        self._topics: dict[str, Topic[Any]] = {}
        self._entities: list[Any] = []

    def _topic(self, name: str, kind: type[_T]) -> Topic[_T]:
        if name not in self._topics:
            self._topics[name] = Topic(self.participant, name, kind)
        return self._topics[name]

    def writer(self, topic: str, kind: type[_T]) -> DataWriter[_T]:
        """A writer of ``kind`` samples on ``topic``."""
        writer = DataWriter(self.participant, self._topic(topic, kind))
        self._entities.append(writer)
        return writer

    def reader(
        self, topic: str, kind: type[_T], handler: Callable[[_T], None], depth: int = 8
    ) -> DataReader[_T]:
        """Call ``handler(sample)`` for each ``kind`` sample on ``topic`` (best effort, keep-last ``depth``).

        Returns:
            The reader (kept alive by this link until :meth:`close`).
        """

        def on_data(reader: DataReader[_T]) -> None:
            try:
                for sample in reader.take(N=depth):
                    if not isinstance(sample, InvalidSample):
                        handler(sample)
            except Exception:  # a bad sample must never kill Cyclone's listener thread
                logger.exception("handler for DDS topic %s failed", topic)

        qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(depth))
        reader = DataReader(
            self.participant, self._topic(topic, kind), qos=qos, listener=Listener(on_data_available=on_data)
        )
        self._entities.append(reader)
        return reader

    def raw_writer(self, topic: str, kind: type[_T]) -> RawWriter:
        """A writer of already-serialised ``kind`` samples on ``topic``."""
        return RawWriter(self.writer(topic, kind))

    def raw_reader(
        self, topic: str, kind: type[_T], handler: Callable[[bytes], None], depth: int = 8
    ) -> DataReader[_T]:
        """Call ``handler(cdr_bytes)`` for each valid sample on ``topic``, without deserialising it."""
        mask = SampleState.Any | ViewState.Any | InstanceState.Any

        def on_data(reader: DataReader[_T]) -> None:
            try:
                samples = ddspy_take(reader._ref, mask, depth)
                if isinstance(samples, int):
                    raise DDSException(samples, f"taking from {topic}")
                for data, info in samples:
                    if info.valid_data:
                        handler(data)
            except Exception:  # never kill Cyclone's listener thread
                logger.exception("raw handler for DDS topic %s failed", topic)

        qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(depth))
        reader = DataReader(
            self.participant, self._topic(topic, kind), qos=qos, listener=Listener(on_data_available=on_data)
        )
        self._entities.append(reader)
        return reader

    def close(self) -> None:
        """Stop the readers' callbacks and drop every entity (Cyclone deletes them when unreferenced)."""
        for entity in self._entities:
            if isinstance(entity, DataReader):
                entity.set_listener(None)
        self._entities.clear()
        self._topics.clear()


class RawWriter:
    """Writes serialised samples (XCDR1 bytes with their 4-byte header) through a ``DataWriter``."""

    def __init__(self, writer: DataWriter[Any]) -> None:
        """Wrap ``writer`` (its topic fixes the type the bytes must encode)."""
        self.writer = writer

    def write(self, payload: bytes) -> None:
        """Publish one sample.

        Raises:
            DDSException: Cyclone refused the write.
        """
        ret = ddspy_write(self.writer._ref, payload)
        if ret < 0:
            raise DDSException(ret, f"writing {len(payload)} bytes")
