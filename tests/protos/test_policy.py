from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from protos.api_gateway import PolicyLoadRequest
from protos.embodiment import DOF27_JOINT_INDICES, JOINT_NAMES, g1
from protos.errors import InvalidInput
from protos.policy import (
    OBSERVATION_TERMS,
    SCHEMA,
    ObsTerm,
    PolicyMetadata,
    check_against_robot,
    default_metadata,
    metadata_path_for,
)
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor


@pytest.fixture
def meta() -> PolicyMetadata:
    return default_metadata(g1(), task="punch")


def test_default_metadata_is_27_dof_plus_hands(meta: PolicyMetadata) -> None:
    assert meta.action_dim == 27 + 2
    assert meta.action_joint_names == [JOINT_NAMES[i] for i in DOF27_JOINT_INDICES]
    assert meta.obs_dim == sum(OBSERVATION_TERMS[t.name] for t in meta.observation)
    assert meta.control_hz == 50.0
    np.testing.assert_allclose(meta.kp, g1().kp)
    check_against_robot(meta, g1())


def test_json_round_trip(meta: PolicyMetadata, tmp_path: Path) -> None:
    path = meta.save(tmp_path / "policy.pt.json")
    raw = json.loads(path.read_text())
    assert raw["schema"] == SCHEMA and raw["format"] == "torchscript"
    assert PolicyMetadata.load(path) == meta


def test_scalar_action_scale_is_broadcast(meta: PolicyMetadata) -> None:
    raw = meta.model_dump(by_alias=True) | {"action_scale": 0.5}
    assert PolicyMetadata.parse(raw).action_scale == [0.5] * 27


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"kp": [1.0] * 28}, "metadata"),
        ({"schema": "other/1"}, "metadata.schema"),
        ({"policy_file": "../policy.pt"}, "metadata.policy_file"),
        ({"observation": []}, "metadata.observation"),
        ({"control_hz": 0}, "metadata.control_hz"),
    ],
)
def test_parse_rejects(meta: PolicyMetadata, change: dict[str, object], field: str) -> None:
    with pytest.raises(InvalidInput) as info:
        PolicyMetadata.parse(meta.model_dump(by_alias=True) | change)
    assert info.value.field == field


def test_parse_rejects_unordered_action_joints(meta: PolicyMetadata) -> None:
    raw = meta.model_dump(by_alias=True)
    raw["action_joint_names"] = list(reversed(raw["action_joint_names"]))
    with pytest.raises(InvalidInput, match="joint_names order"):
        PolicyMetadata.parse(raw)


def test_load_missing_or_broken(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="does not exist"):
        PolicyMetadata.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InvalidInput, match="JSON"):
        PolicyMetadata.load(tmp_path / "bad.json")


@pytest.mark.parametrize(
    ("update", "field"),
    [
        ({"joint_names": list(reversed(JOINT_NAMES))}, "metadata.joint_names"),
        ({"kp": (g1().kp * 1.5).tolist()}, "metadata.kp"),
        ({"kd": (g1().kd * 0 + 1).tolist()}, "metadata.kd"),
        ({"control_hz": 100.0}, "metadata.control_hz"),
        ({"observation": [ObsTerm(name="base_lin_vel", size=3)]}, "metadata.observation.0.name"),
        ({"observation": [ObsTerm(name="joint_pos_rel", size=27)]}, "metadata.observation.0.size"),
        ({"default_joint_pos": [9.0] * 29}, "metadata.default_joint_pos"),
    ],
)
def test_robot_check_refuses_mismatch(meta: PolicyMetadata, update: dict[str, object], field: str) -> None:
    bad = meta.model_copy(update=update)
    with pytest.raises(InvalidInput) as info:
        check_against_robot(bad, g1())
    assert info.value.field == field
    assert "does not match the robot" in info.value.reason


def test_robot_check_lists_every_problem(meta: PolicyMetadata) -> None:
    bad = meta.model_copy(update={"kp": [1.0] * 29, "control_hz": 25.0})
    with pytest.raises(InvalidInput) as info:
        check_against_robot(bad, g1())
    assert "kp:" in info.value.reason and "control_hz:" in info.value.reason


def test_export_rsl_rl_actor_matches_the_actor(meta: PolicyMetadata, tmp_path: Path) -> None:
    from onnx.reference import ReferenceEvaluator
    from tensordict import TensorDict

    actor = build_rsl_rl_actor(meta, hidden_dims=(32, 32), seed=3)
    paths = export_rsl_rl_actor(actor, meta, tmp_path)
    assert paths["torchscript"] == tmp_path / "policy.pt.json"
    assert paths["onnx"] == metadata_path_for(tmp_path / "policy.onnx")
    for fmt, path in paths.items():
        loaded = PolicyMetadata.load(path)
        assert loaded.format == fmt and (tmp_path / loaded.policy_file).is_file()
    obs = torch.randn(1, meta.obs_dim)
    with torch.no_grad():
        expected = actor(TensorDict({"policy": obs}, batch_size=[1])).numpy()
        scripted = torch.jit.load(str(tmp_path / "policy.pt"))(obs).numpy()
    onnx_out = ReferenceEvaluator(str(tmp_path / "policy.onnx")).run(None, {"obs": obs.numpy()})[0]
    assert expected.shape == (1, 29)
    np.testing.assert_allclose(scripted, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(onnx_out, expected, rtol=1e-4, atol=1e-5)


def test_load_request_needs_exactly_one_source() -> None:
    assert PolicyLoadRequest(artifact_id="job-1").artifact_id == "job-1"
    with pytest.raises(ValueError, match="exactly one"):
        PolicyLoadRequest()
    with pytest.raises(ValueError, match="exactly one"):
        PolicyLoadRequest(artifact_id="a", path="b")
