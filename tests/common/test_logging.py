from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator

import pytest

from services.common.logging import setup_logging


@pytest.fixture(autouse=True)
def restore_root() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_text_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DREAMCTL_LOG_JSON", raising=False)
    stream = io.StringIO()
    setup_logging("debug", "prior", stream=stream)
    setup_logging("info", "prior", stream=stream)  # replaces, does not duplicate
    logging.getLogger("services.prior.api.app").info("sampled %d clips", 8)
    logging.getLogger("x").debug("hidden")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1
    assert lines[0].endswith("Z INFO  prior services.prior.api.app: sampled 8 clips")


def test_json_lines_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DREAMCTL_LOG_JSON", "1")
    stream = io.StringIO()
    setup_logging("INFO", "trainer", stream=stream)
    log = logging.getLogger("services.trainer.worker")
    log.warning("job %s slow", "j-1", extra={"job_id": "j-1"})
    try:
        raise ValueError("bad\nthing")
    except ValueError:
        log.exception("failed")
    first, second = (json.loads(line) for line in stream.getvalue().splitlines())
    assert first["level"] == "WARNING" and first["service"] == "trainer"
    assert first["msg"] == "job j-1 slow" and first["job_id"] == "j-1"
    assert "ValueError: bad" in second["exc"]


def test_unknown_level_refused() -> None:
    with pytest.raises(ValueError, match="unknown log level"):
        setup_logging("chatty")
