"""The exported-policy contract: the metadata JSON the RL trainer writes beside a policy file.

A policy artifact is a directory (``$DREAMCTL_HOME/policies/<id>/``) holding one or both of::

    policy.pt        TorchScript module: forward(obs (1, obs_dim) f32) -> action (1, action_dim) f32
    policy.pt.json   its PolicyMetadata (format "torchscript")
    policy.onnx      ONNX graph, input "obs", output "actions", same shapes
    policy.onnx.json its PolicyMetadata (format "onnx")

The metadata of policy file ``X`` is always ``X.json``. Observation normalisation, if the
trainer used it, is baked into the exported module (rsl-rl exports its normaliser).

Action semantics (the gateway applies exactly this)::

    q_target = default_joint_pos                                  # every joint, incl. locked ones
    if action_offset == "reference":                              # residual on the reference motion
        q_target[action_joints] = reference.joint_pos[k + 1][action_joints]
    q_target[action_joints] += action_scale * action[:n_joints]   # n_joints = len(action_joint_names)
    q_target = clip(q_target, joint limits)
    hand_cmd = (action[n_joints:] > hand_command_threshold)       # 1 = close, 0 = open
    tau = kp * (q_target - q) - kd * dq                           # on the robot, at the physics rate

where ``k`` is the reference frame the observation was built at (the policy's ``reference.npz``,
one frame per control period, held at its last frame).

Observations are the concatenation of ``observation`` terms in order, each ``clip(scale * term)``;
the term names and sizes the gateway can build are :data:`OBSERVATION_TERMS`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from protos.api import FiniteJsonObject
from protos.embodiment import DOF27_JOINT_INDICES, JOINT_NAMES, NUM_JOINTS, G1Embodiment
from protos.errors import InvalidInput
from protos.reference_motion import REFERENCE_OFFSETS_S, REFERENCE_ROOT_DIM
from protos.task_command import TaskCommandSpec

if TYPE_CHECKING:  # pragma: no cover
    pass

__all__ = [
    "AUTONOMOUS_OBSERVATION",
    "CONTROL_HZ",
    "DEFAULT_OBSERVATION",
    "HAND_COMMAND_NAMES",
    "METADATA_FILES",
    "OBSERVATION_TERMS",
    "POLICY_FILES",
    "REFERENCE_FILE",
    "REFERENCE_TERMS",
    "SCHEMA",
    "ActionOffset",
    "ObsTerm",
    "PolicyFormat",
    "PolicyMetadata",
    "check_against_robot",
    "default_metadata",
    "metadata_path_for",
]

SCHEMA = "dreamctl.policy/1"
"""Schema string of every policy metadata file."""
CONTROL_HZ = 50.0
"""Policy rate, Hz (paper §III-C)."""
HAND_COMMAND_NAMES: tuple[str, ...] = ("left_hand", "right_hand")
"""The two hand open/close commands that follow the joint actions (paper §III-C)."""
PolicyFormat = Literal["torchscript", "onnx"]
"""Exported policy file formats."""
MAX_GAIN = 10_000.0
"""Largest kp (N·m/rad) or kd (N·m·s/rad) accepted: 100 × the G1's largest kp (≈ 99, armature ×
(2π·10 Hz)²); the gateway also checks the gains equal the robot's."""
MAX_SCALE = 1000.0
"""Largest magnitude of an observation scale, clip, action scale or hand threshold (they are
O(0.01–100) in practice; bigger values are typing mistakes)."""
MAX_CONTROL_HZ = 1000.0
"""Highest policy rate, Hz (the physics runs at 200–500 Hz; the policy at 50 Hz)."""
_METADATA = ConfigDict(extra="forbid", populate_by_name=True, allow_inf_nan=False)
"""Metadata arrives in uploads too: no unknown fields, every float finite."""
Gain = Annotated[float, Field(ge=0.0, le=MAX_GAIN)]
Scale = Annotated[float, Field(ge=-MAX_SCALE, le=MAX_SCALE)]
JointPos = Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi)]
"""A joint angle, rad (G1 limits lie within ±3.1 rad)."""
ActionOffset = Literal["default_pose", "reference"]
"""What joint actions are offsets from (:attr:`PolicyMetadata.action_offset`)."""
METADATA_FILES: dict[PolicyFormat, str] = {"torchscript": "policy.pt.json", "onnx": "policy.onnx.json"}
"""Metadata file names inside a policy artifact directory, in the order the gateway prefers them."""
POLICY_FILES: dict[PolicyFormat, str] = {"torchscript": "policy.pt", "onnx": "policy.onnx"}
"""Policy file name by format."""

OBSERVATION_TERMS: dict[str, int] = {
    "base_ang_vel": 3,
    "projected_gravity": 3,
    "base_quat": 4,
    "joint_pos_rel": NUM_JOINTS,
    "joint_vel_rel": NUM_JOINTS,
    "last_action": len(DOF27_JOINT_INDICES) + len(HAND_COMMAND_NAMES),
    "hand_state": len(HAND_COMMAND_NAMES),
    "object_pose_b": 7,
    "clock": 3,
    "ref_joint_pos": len(REFERENCE_OFFSETS_S) * NUM_JOINTS,
    "ref_root": len(REFERENCE_OFFSETS_S) * REFERENCE_ROOT_DIM,
    "ref_hand_state": len(REFERENCE_OFFSETS_S) * len(HAND_COMMAND_NAMES),
}
"""Observation terms the robot side provides, name → size. ``base_ang_vel``: IMU gyro (rad/s);
``projected_gravity``: unit gravity in the IMU frame; ``base_quat``: IMU quaternion w x y z;
``joint_pos_rel``: q − default_joint_pos (29); ``joint_vel_rel``: dq (29); ``last_action``: the
previous raw policy output (27 + 2); ``hand_state``: measured hand closure (2);
``object_pose_b``: task object xyz + quat w x y z in the pelvis frame (7); ``clock``: the
episode clock phase p = t/T (T = :attr:`TaskCommandSpec.episode_s`, p held at 1 after it), sin 2πp,
cos 2πp (3). The ``ref_*`` terms
read the reference motion the policy tracks at t, t+0.1 s, t+0.2 s (``protos.reference_motion``):
``ref_joint_pos`` (3 × 29, relative to the default pose), ``ref_root`` (3 × 10: height, gravity
in the root frame, root-frame linear and angular velocity), ``ref_hand_state`` (3 × 2). A policy
with reference terms carries its reference as :data:`REFERENCE_FILE` in its directory."""

REFERENCE_TERMS: frozenset[str] = frozenset({"ref_joint_pos", "ref_root", "ref_hand_state"})
"""Observation terms that need the policy's reference motion."""
REFERENCE_FILE = "reference.npz"
"""RobotTrajectory file, beside the policy, of the motion a reference-tracking policy follows."""


def metadata_path_for(policy_path: str | Path) -> Path:
    """The metadata file of a policy file: ``policy.pt`` → ``policy.pt.json``."""
    path = Path(policy_path)
    return path.with_name(path.name + ".json")


class ObsTerm(BaseModel):
    """One observation term: ``clip(scale * term(state), -clip, clip)``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    """Term name, a key of :data:`OBSERVATION_TERMS` for the gateway to accept it."""
    size: int = Field(gt=0)
    """Number of values the term contributes."""
    scale: float = Field(default=1.0, ge=-MAX_SCALE, le=MAX_SCALE)
    """Multiplier applied before clipping (e.g. 0.05 for joint velocities)."""
    clip: float | None = Field(default=None, gt=0, le=MAX_SCALE)
    """Symmetric clip after scaling; None = no clip."""


DEFAULT_OBSERVATION: tuple[ObsTerm, ...] = (
    ObsTerm(name="base_ang_vel", size=3, scale=0.25),
    ObsTerm(name="projected_gravity", size=3),
    ObsTerm(name="joint_pos_rel", size=NUM_JOINTS),
    ObsTerm(name="joint_vel_rel", size=NUM_JOINTS, scale=0.05),
    ObsTerm(name="last_action", size=OBSERVATION_TERMS["last_action"]),
    ObsTerm(name="hand_state", size=2),
    ObsTerm(name="object_pose_b", size=7),
)
"""The proprioceptive layout of the default metadata (scales as in legged_gym's G1 config)."""

AUTONOMOUS_OBSERVATION: tuple[ObsTerm, ...] = (*DEFAULT_OBSERVATION, ObsTerm(name="clock", size=3))
"""The paper's policy input (§III-C, DESIGN.md "RL"): what a real G1 measures, the task object or
goal pose in the pelvis frame and the episode clock; no reference motion."""


def _finite_list(name: str, values: list[float]) -> list[float]:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must hold finite numbers")
    return values


class PolicyMetadata(BaseModel):
    """Everything the gateway needs to run an exported policy, and to refuse one that does not fit."""

    model_config = _METADATA

    schema_: Literal["dreamctl.policy/1"] = Field(default="dreamctl.policy/1", alias="schema")
    """Always :data:`SCHEMA`."""
    task: str = Field(min_length=1)
    """Task name (trainer task / scene registry key), e.g. ``none``, ``punch``."""
    format: PolicyFormat
    """File format of ``policy_file``."""
    policy_file: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    """File name of the policy, in the metadata file's directory (no path separators)."""
    control_hz: float = Field(default=CONTROL_HZ, gt=0, le=MAX_CONTROL_HZ)
    """Rate the policy was trained at, Hz."""
    joint_names: list[str]
    """Order of every per-joint array below; must equal ``embodiment.JOINT_NAMES``."""
    action_joint_names: list[str]
    """Joints driven by the action, in action order (27-DoF: all but waist roll/pitch)."""
    hand_command_names: list[str] = Field(default_factory=lambda: list(HAND_COMMAND_NAMES))
    """Hand commands that follow the joint actions."""
    hand_command_threshold: float = Field(default=0.0, ge=-MAX_SCALE, le=MAX_SCALE)
    """Hand action above this ⇒ close (1), else open (0)."""
    default_joint_pos: list[JointPos]
    """Default pose, rad, per ``joint_names``; locked joints are held here."""
    kp: list[Gain]
    """Position gains used in training, N·m/rad, per ``joint_names``."""
    kd: list[Gain]
    """Velocity gains used in training, N·m·s/rad, per ``joint_names``."""
    action_scale: list[Scale]
    """Per action joint, rad per unit action (a single number is broadcast)."""
    observation: list[ObsTerm] = Field(min_length=1)
    """Ordered observation terms."""
    action_offset: ActionOffset = "default_pose"
    """What the joint actions are offsets from: the default pose, or the reference motion's next
    frame (a residual tracking policy: zero action replays the reference through the PD loop)."""
    task_command: TaskCommandSpec | None = None
    """The task interface of an autonomous policy (clock length, target range): the gateway runs
    it from a task command validated against this. None: no task command (e.g. reference tracking)."""
    meta: FiniteJsonObject = Field(default_factory=dict)
    """Free-form provenance (trainer job id, iteration, git revision...)."""

    @field_validator("action_scale", mode="before")
    @classmethod
    def _broadcast_scale(cls, value: object, info: Any) -> object:
        if isinstance(value, int | float):
            return [float(value)] * len(info.data.get("action_joint_names", []))
        return value

    @model_validator(mode="after")
    def _consistent(self) -> PolicyMetadata:
        n = len(self.joint_names)
        if len(set(self.joint_names)) != n:
            raise ValueError("joint_names has duplicates")
        for name in ("default_joint_pos", "kp", "kd"):
            values = _finite_list(name, getattr(self, name))
            if len(values) != n:
                raise ValueError(f"{name} has {len(values)} values, joint_names has {n}")
        if min(self.kp + self.kd, default=0.0) < 0:
            raise ValueError("kp and kd must be >= 0")
        unknown = [j for j in self.action_joint_names if j not in self.joint_names]
        if unknown:
            raise ValueError(f"action_joint_names not in joint_names: {unknown}")
        order = [self.joint_names.index(j) for j in self.action_joint_names]
        if order != sorted(set(order)):
            raise ValueError("action_joint_names must follow joint_names order without duplicates")
        if len(_finite_list("action_scale", self.action_scale)) != len(self.action_joint_names):
            raise ValueError(
                f"action_scale has {len(self.action_scale)} values, "
                f"action_joint_names has {len(self.action_joint_names)}"
            )
        names = [t.name for t in self.observation]
        if len(set(names)) != len(names):
            raise ValueError("observation term names must be unique")
        if self.action_offset == "reference" and not any(n.startswith("ref_") for n in names):
            raise ValueError("action_offset 'reference' needs a reference motion (no ref_ observation term)")
        if "clock" in names and self.task_command is None:
            raise ValueError("a clock observation needs task_command.episode_s")
        return self

    @property
    def autonomous(self) -> bool:
        """True when the policy needs no reference motion at run time (the paper's formulation)."""
        refs = any(t.name in REFERENCE_TERMS for t in self.observation)
        return self.action_offset == "default_pose" and not refs

    @property
    def obs_dim(self) -> int:
        """Length of the observation vector."""
        return sum(t.size for t in self.observation)

    @property
    def action_dim(self) -> int:
        """Length of the action vector: joint actions then hand commands."""
        return len(self.action_joint_names) + len(self.hand_command_names)

    @property
    def action_indices(self) -> list[int]:
        """Indices into ``joint_names`` of the action joints."""
        return [self.joint_names.index(j) for j in self.action_joint_names]

    @classmethod
    def load(cls, path: str | Path) -> PolicyMetadata:
        """Read and validate a metadata JSON file.

        Raises:
            InvalidInput: The file is missing, not JSON, or fails validation (field named).
        """
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise InvalidInput("metadata", f"{path} does not exist") from None
        except (OSError, ValueError) as exc:
            raise InvalidInput("metadata", f"{path} is not readable JSON ({exc})") from None
        return cls.parse(raw, source=str(path))

    @classmethod
    def parse(cls, raw: Any, source: str = "metadata") -> PolicyMetadata:
        """Validate a decoded JSON object, raising :class:`InvalidInput` naming the first bad field."""
        try:
            return cls.model_validate(raw)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"])
            field = f"metadata.{where}" if where else "metadata"
            raise InvalidInput(field, f"{err['msg'].removeprefix('Value error, ')} ({source})") from None

    def save(self, path: str | Path) -> Path:
        """Write the metadata as indented JSON; returns the path."""
        path = Path(path)
        path.write_text(json.dumps(self.model_dump(by_alias=True), indent=2) + "\n")
        return path


def default_metadata(
    robot: G1Embodiment, task: str = "none", fmt: PolicyFormat = "torchscript", action_scale: float = 0.25
) -> PolicyMetadata:
    """Metadata of a 27-DoF + 2 hands policy on ``robot`` with :data:`DEFAULT_OBSERVATION`.

    Args:
        robot: The embodiment (``protos.embodiment.g1()``): gains and default pose come from it.
        task: Task name.
        fmt: Policy file format.
        action_scale: rad per unit action for every joint (0.25 as in legged_gym / mjlab G1).
    """
    action_joints = [JOINT_NAMES[i] for i in DOF27_JOINT_INDICES]
    return PolicyMetadata(
        task=task,
        format=fmt,
        policy_file=POLICY_FILES[fmt],
        joint_names=list(JOINT_NAMES),
        action_joint_names=action_joints,
        default_joint_pos=robot.lock_waist(robot.default_pos).tolist(),
        kp=robot.kp.tolist(),
        kd=robot.kd.tolist(),
        action_scale=[action_scale] * len(action_joints),
        observation=list(DEFAULT_OBSERVATION),
    )


def check_against_robot(
    meta: PolicyMetadata, robot: G1Embodiment, control_hz: float = CONTROL_HZ, gain_rtol: float = 1e-4
) -> None:
    """Refuse a policy whose joint order, gains, action space, rate or observation layout differ.

    Args:
        meta: The policy's metadata.
        robot: The robot it would run on.
        control_hz: The gateway's control rate.
        gain_rtol: Relative tolerance on kp/kd (JSON round trips are exact; this absorbs float32).

    Raises:
        InvalidInput: Every mismatch, in one message; ``field`` names the first.
    """
    problems: list[tuple[str, str]] = []
    if tuple(meta.joint_names) != robot.joint_names:
        diff = next(
            (i for i, (a, b) in enumerate(zip(meta.joint_names, robot.joint_names, strict=False)) if a != b),
            min(len(meta.joint_names), len(robot.joint_names)),
        )
        problems.append(("joint_names", f"joint order differs from the robot's at index {diff}"))
    else:
        for name, ours in (("kp", robot.kp), ("kd", robot.kd)):
            theirs = np.asarray(getattr(meta, name))
            bad = np.flatnonzero(~np.isclose(theirs, ours, rtol=gain_rtol, atol=1e-9))
            if bad.size:
                j = int(bad[0])
                problems.append(
                    (
                        name,
                        f"{len(bad)} gains differ, e.g. {JOINT_NAMES[j]}: {theirs[j]:.6g} vs {ours[j]:.6g}",
                    )
                )
        pos = np.asarray(meta.default_joint_pos)
        out = np.flatnonzero((pos < robot.pos_lower) | (pos > robot.pos_upper))
        if out.size:
            problems.append(("default_joint_pos", f"outside joint limits at {JOINT_NAMES[int(out[0])]}"))
    allowed = ([JOINT_NAMES[i] for i in DOF27_JOINT_INDICES], list(JOINT_NAMES))
    if meta.action_joint_names not in allowed:
        problems.append(
            ("action_joint_names", "must be the 27-DoF joints (waist roll/pitch locked) or all 29")
        )
    if list(meta.hand_command_names) != list(HAND_COMMAND_NAMES):
        problems.append(("hand_command_names", f"must be {list(HAND_COMMAND_NAMES)}"))
    if not math.isclose(meta.control_hz, control_hz):
        problems.append(
            ("control_hz", f"policy runs at {meta.control_hz} Hz, the gateway at {control_hz} Hz")
        )
    for k, term in enumerate(meta.observation):
        size = OBSERVATION_TERMS.get(term.name)
        if size is None:
            known = ", ".join(OBSERVATION_TERMS)
            problems.append((f"observation.{k}.name", f"unknown term {term.name!r} (known: {known})"))
        elif term.name == "last_action" and term.size != meta.action_dim:
            problems.append((f"observation.{k}.size", f"last_action must be {meta.action_dim}"))
        elif term.name != "last_action" and term.size != size:
            problems.append((f"observation.{k}.size", f"{term.name} has {size} values, not {term.size}"))
    if problems:
        message = "; ".join(f"{f}: {r}" for f, r in problems)
        raise InvalidInput(f"metadata.{problems[0][0]}", f"policy does not match the robot: {message}")
