"""Process-wide logging set-up for services and workers: one line per record.

Text (default)::

    2026-01-01T12:00:00.123Z INFO  prior services.prior.api.app: sampled 8 clips in 2.1 s

JSON (``DREAMCTL_LOG_JSON=1``), one object per line, with any ``extra=`` fields merged in::

    {"ts": "2026-01-01T12:00:00.123Z", "level": "INFO", "service": "prior",
     "logger": "services.prior.api.app", "msg": "sampled 8 clips in 2.1 s", "job_id": "j-42"}

Call :func:`setup_logging` once at the entry point, then run uvicorn with ``log_config=None`` so
its loggers propagate here.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from typing import IO, Any

__all__ = ["JSON_ENV", "JsonFormatter", "TextFormatter", "setup_logging"]

JSON_ENV = "DREAMCTL_LOG_JSON"
"""Environment variable that selects JSON lines when set to 1/true/yes/on."""

_STANDARD_ATTRS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


def _timestamp(record: logging.LogRecord) -> str:
    seconds = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
    return f"{seconds}.{int(record.msecs):03d}Z"


class TextFormatter(logging.Formatter):
    """``<UTC time> <LEVEL> <service> <logger>: <message>``; tracebacks follow on their own lines."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        """Render one record."""
        head = f"{_timestamp(record)} {record.levelname:<5} {self.service} {record.name}"
        line = f"{head}: {record.getMessage()}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        if record.stack_info:
            line += "\n" + self.formatStack(record.stack_info)
        return line


class JsonFormatter(logging.Formatter):
    """One JSON object per record; the traceback, if any, is the string field ``exc``."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        """Render one record."""
        entry: dict[str, Any] = {
            "ts": _timestamp(record),
            "level": record.levelname,
            "service": self.service,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STANDARD_ATTRS and key not in entry:
                entry[key] = value
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str, ensure_ascii=False)


def _json_from_env() -> bool:
    return os.environ.get(JSON_ENV, "").strip().lower() in {"1", "true", "yes", "on"}


def setup_logging(
    level: str | int = "INFO",
    service: str = "dreamctl",
    *,
    json_lines: bool | None = None,
    stream: IO[str] | None = None,
) -> logging.Handler:
    """Send every log record of the process to one stream handler on the root logger.

    Calling it again replaces the handler it installed before (not handlers others added).

    Args:
        level: Root level, a name (``"debug"`` works) or a number.
        service: Name written on every line.
        json_lines: JSON output; ``None`` reads ``DREAMCTL_LOG_JSON``.
        stream: Where to write; default ``sys.stderr``.

    Returns:
        The installed handler.

    Raises:
        ValueError: ``level`` is not a known level name.
    """
    if isinstance(level, str):
        name = level.strip().upper()
        if name not in logging.getLevelNamesMapping():
            raise ValueError(f"unknown log level {level!r}")
        level = logging.getLevelNamesMapping()[name]
    use_json = _json_from_env() if json_lines is None else json_lines
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter(service) if use_json else TextFormatter(service))
    handler.set_name("dreamctl")
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == "dreamctl"]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers.clear()
        logging.getLogger(name).propagate = True
    return handler
