"""The model registry: start-up checkpoints, finished checkpoints found in the store by id, no model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from protos.errors import InvalidInput
from services.common.artifacts import ArtifactStore
from services.prior.api.model_registry import ModelRegistry, is_finished_checkpoint


def _copy(tiny_checkpoint: Path, to: Path, **config: object) -> Path:
    shutil.copytree(tiny_checkpoint, to)
    if config:
        cfg = json.loads((to / "config.json").read_text())
        (to / "config.json").write_text(json.dumps(cfg | config))
    return to


def test_finished_checkpoints(tiny_checkpoint: Path, tmp_path: Path) -> None:
    assert is_finished_checkpoint(tiny_checkpoint)
    cfg = json.loads((tiny_checkpoint / "config.json").read_text())
    assert cfg["step"] == cfg["extra"]["train"]["steps"] == 40
    assert not is_finished_checkpoint(_copy(tiny_checkpoint, tmp_path / "mid", step=20))  # saved mid-training
    assert not is_finished_checkpoint(_copy(tiny_checkpoint, tmp_path / "other", format="x/1"))
    no_weights = _copy(tiny_checkpoint, tmp_path / "no-weights")
    (no_weights / "model.safetensors").unlink()
    assert not is_finished_checkpoint(no_weights)
    assert not is_finished_checkpoint(tmp_path / "absent")


def test_no_model_then_one_found_in_the_store(tiny_checkpoint: Path, tmp_path: Path) -> None:
    store = ArtifactStore(tmp_path)
    registry = ModelRegistry(store, [])
    assert registry.default is None and registry.info() == []
    with pytest.raises(InvalidInput, match="train one with POST /v1/trainings") as exc:
        registry.get(None, "body.model")
    assert exc.value.field == "body.model"
    with pytest.raises(InvalidInput, match="unknown model 'new'"):
        registry.get("new")

    _copy(tiny_checkpoint, tmp_path / "checkpoints" / "new")
    _copy(tiny_checkpoint, tmp_path / "checkpoints" / "half", step=10)
    assert registry.get("new").path == (tmp_path / "checkpoints" / "new").resolve()
    with pytest.raises(InvalidInput, match="unknown model 'half'"):
        registry.get("half")
    with pytest.raises(InvalidInput):
        registry.get("../new")
    _copy(tiny_checkpoint, tmp_path / "checkpoints" / "listed")
    assert [(m.id, m.default, m.step) for m in registry.info()] == [("new", False, 40), ("listed", False, 40)]
    with pytest.raises(InvalidInput, match="no model"):  # found models never become the default
        registry.get(None)


def test_start_up_checkpoints_come_first_and_stay_the_default(tiny_checkpoint: Path, tmp_path: Path) -> None:
    _copy(tiny_checkpoint, tmp_path / "checkpoints" / "a")
    _copy(tiny_checkpoint, tmp_path / "checkpoints" / "b")
    registry = ModelRegistry(ArtifactStore(tmp_path), ["b", str(tiny_checkpoint)])
    assert registry.default == "b" and registry.get(None).id == "b"
    ids = [m.id for m in registry.info()]
    assert ids == ["b", tiny_checkpoint.name, "a"]
    with pytest.raises(InvalidInput, match=r"checkpoint\[0\]"):
        ModelRegistry(ArtifactStore(tmp_path), ["absent"])
