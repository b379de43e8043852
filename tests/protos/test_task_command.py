"""Task commands of autonomous policies: the spec in the metadata, validation of a command."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import AUTONOMOUS_OBSERVATION, REFERENCE_TERMS, PolicyMetadata, default_metadata
from protos.task_command import TaskCommand, TaskCommandSpec, validate_command

SPEC = TaskCommandSpec(
    episode_s=4.0,
    goal_time_s=2.0,
    target_object="target",
    target_lower=[0.3, -0.3, 0.8],
    target_upper=[0.6, 0.1, 1.2],
)


def test_a_command_inside_the_range_is_accepted() -> None:
    cmd = validate_command(SPEC, TaskCommand(target_pos=[0.5, -0.05, 1.0]))
    assert cmd.target_pos == [0.5, -0.05, 1.0]
    assert validate_command(TaskCommandSpec(episode_s=3.0), None).target_pos is None


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (TaskCommand(target_pos=[0.9, 0.0, 1.0]), "x = 0.900 m is outside"),
        (TaskCommand(target_pos=[0.5, 0.0, 0.2]), "z = 0.200 m is outside"),
        (TaskCommand(), "needs a target"),
        (None, "needs a target"),
    ],
)
def test_bad_commands_name_the_field(command: TaskCommand | None, reason: str) -> None:
    with pytest.raises(InvalidInput, match=reason) as info:
        validate_command(SPEC, command)
    assert info.value.field == "command.target_pos"


def test_a_target_for_a_policy_without_one_is_refused() -> None:
    with pytest.raises(InvalidInput, match="takes no target"):
        validate_command(TaskCommandSpec(episode_s=3.0), TaskCommand(target_pos=[0.5, 0.0, 1.0]))


@pytest.mark.parametrize("bad", [[0.1, 0.2], [0.1, float("nan"), 0.3], [1e999, 0.0, 0.0]])
def test_malformed_targets_are_rejected_by_the_schema(bad: list[float]) -> None:
    with pytest.raises(ValidationError, match="target_pos"):
        TaskCommand(target_pos=bad)


def test_spec_consistency() -> None:
    with pytest.raises(ValidationError, match="target_lower"):
        TaskCommandSpec(episode_s=2.0, target_object="target")
    with pytest.raises(ValidationError, match="<= target_upper"):
        TaskCommandSpec(episode_s=2.0, target_object="t", target_lower=[1, 0, 0], target_upper=[0, 0, 0])


def test_autonomous_metadata_has_a_clock_and_no_reference_term() -> None:
    base = default_metadata(g1(), task="punch")
    meta = base.model_copy(update={"observation": list(AUTONOMOUS_OBSERVATION), "task_command": SPEC})
    meta = PolicyMetadata.parse(meta.model_dump(by_alias=True))
    assert meta.autonomous and meta.task_command == SPEC
    assert not {t.name for t in meta.observation} & REFERENCE_TERMS
    with pytest.raises(InvalidInput, match="clock observation needs task_command"):
        PolicyMetadata.parse(meta.model_dump(by_alias=True) | {"task_command": None})
