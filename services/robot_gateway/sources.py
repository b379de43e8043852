"""What the gateway runs in its ``running`` mode: a policy, or an open-loop reference.

A source yields one :class:`SourceOutput` per control period; the gateway ramps in to its
``initial_pose`` first and applies the safety clamps to every output (``gateway.py``).

- :class:`PolicySource`: observation → exported policy → joint targets + hand commands
  (``protos.policy`` action semantics).
- :class:`TrajectorySource`: a RobotTrajectory resampled to the control rate (open-loop).
- :class:`RecordingSource`: the commands of a ``.dcrec`` recording, one per period (open-loop).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from protos.embodiment import G1Embodiment
from protos.errors import InvalidInput
from protos.robot import CMD_FLAG_DAMPING, CommandMsg, StateMsg
from protos.trajectory import RobotTrajectory
from services.robot_gateway.observations import ObservationBuilder
from services.robot_gateway.policy_runner import LoadedPolicy
from services.robot_gateway.recording import KIND_COMMAND, read_recording

__all__ = [
    "CommandSource",
    "PolicySource",
    "RecordingSource",
    "SourceOutput",
    "TrajectorySource",
]


@dataclass
class SourceOutput:
    """One period's targets, before the safety clamps.

    Attributes:
        q: (29,) joint position targets, rad.
        hand_cmd: (2,) hand commands, 0 open, 1 closed.
        kp: (29,) position gains.
        kd: (29,) velocity gains.
    """

    q: np.ndarray
    hand_cmd: np.ndarray
    kp: np.ndarray
    kd: np.ndarray


class CommandSource(Protocol):
    """A producer of joint targets, one per control period."""

    name: str
    """Shown in the status (``task (file)``)."""
    initial_pose: np.ndarray
    """(29,) pose to ramp in to before the first :meth:`step`."""
    kp: np.ndarray
    """(29,) gains used during ramp-in."""
    kd: np.ndarray
    """(29,) gains used during ramp-in."""

    def reset(self) -> None:
        """Prepare for a run (called when ramp-in ends)."""
        ...

    def step(self, state: StateMsg) -> SourceOutput | None:
        """Targets for this period, or None when the source has finished."""
        ...


class PolicySource:
    """Run an exported policy on observations built from the newest state."""

    def __init__(self, policy: LoadedPolicy) -> None:
        """Wrap a loaded, robot-checked policy."""
        meta = policy.meta
        self.policy = policy
        self.name = f"{meta.task} ({Path(policy.info.metadata_path).name})"
        self.builder = ObservationBuilder(meta, policy.reference)
        self.initial_pose = np.asarray(meta.default_joint_pos, dtype=np.float64)
        self.kp = np.asarray(meta.kp, dtype=np.float64)
        self.kd = np.asarray(meta.kd, dtype=np.float64)
        self._index = np.asarray(meta.action_indices)
        self._scale = np.asarray(meta.action_scale, dtype=np.float64)
        self._n = len(self._index)
        self._threshold = meta.hand_command_threshold
        self._residual = meta.action_offset == "reference"
        if self._residual and policy.reference is None:
            raise InvalidInput("policy", "action_offset 'reference' but the policy has no reference motion")
        self.last_action = np.zeros(meta.action_dim)
        """The previous raw action (the ``last_action`` observation)."""
        self.last_obs = np.zeros(meta.obs_dim, dtype=np.float32)
        """The previous observation (for the recording and tests)."""

    def reset(self) -> None:
        """Zero the last action and reset the policy's recurrent state."""
        self.last_action = np.zeros_like(self.last_action)
        self.builder.reset()
        self.policy.runner.reset()

    def step(self, state: StateMsg) -> SourceOutput:
        """Observation → action → targets.

        Raises:
            FloatingPointError: The policy produced NaN or infinity (the gateway damps).
        """
        obs = self.builder.build(state, self.last_action)
        action = self.policy.runner(obs)
        if not np.isfinite(action).all():
            raise FloatingPointError("policy output holds NaN or infinity")
        self.last_obs, self.last_action = obs, action
        q = self.initial_pose.copy()
        if self._residual:
            ref = self.policy.reference
            assert ref is not None
            # the builder advanced to the next frame: the one this action's targets lead to
            k = min(self.builder.frame, ref.num_frames - 1)
            q[self._index] = ref.joint_pos[k][self._index]
        q[self._index] += self._scale * action[: self._n]
        hand = (action[self._n :] > self._threshold).astype(np.float64)
        return SourceOutput(q=q, hand_cmd=hand, kp=self.kp, kd=self.kd)


class TrajectorySource:
    """Play a RobotTrajectory's joint positions (and hand states) open-loop at the control rate."""

    def __init__(self, trajectory: RobotTrajectory, control_hz: float, robot: G1Embodiment) -> None:
        """Resample ``trajectory`` to ``control_hz``; gains are the robot's."""
        clip = trajectory.resample(control_hz) if trajectory.fps != control_hz else trajectory
        self.name = f"trajectory ({clip.num_frames} frames at {control_hz:g} Hz)"
        self._q = np.asarray(clip.joint_pos, dtype=np.float64)
        hands = clip.hand_state if clip.hand_state is not None else np.zeros((clip.num_frames, 2))
        self._hands = np.asarray(hands, dtype=np.float64)
        self.initial_pose = self._q[0].copy()
        self.kp, self.kd = robot.kp.copy(), robot.kd.copy()
        self._i = 0

    def reset(self) -> None:
        """Rewind to the first frame."""
        self._i = 0

    def step(self, state: StateMsg) -> SourceOutput | None:
        """The next frame, or None after the last."""
        if self._i >= len(self._q):
            return None
        out = SourceOutput(q=self._q[self._i], hand_cmd=self._hands[self._i], kp=self.kp, kd=self.kd)
        self._i += 1
        return out


class RecordingSource:
    """Replay the (non-damping) commands of a recording, one per control period."""

    def __init__(self, path: Path) -> None:
        """Read the commands of the recording at ``path``.

        Raises:
            InvalidInput: Not a recording, or it holds no usable command.
        """
        _, records = read_recording(path)
        commands: list[CommandMsg] = []
        for record in records:
            if record.kind == KIND_COMMAND:
                msg = record.decode()
                assert isinstance(msg, CommandMsg)
                if not msg.flags & CMD_FLAG_DAMPING:
                    commands.append(msg)
        if not commands:
            raise InvalidInput("recording", f"{path} holds no non-damping command to replay")
        self.name = f"recording ({path.name}, {len(commands)} commands)"
        self._commands = commands
        self.initial_pose = commands[0].q.copy()
        self.kp, self.kd = commands[0].kp.copy(), commands[0].kd.copy()
        self._i = 0

    def reset(self) -> None:
        """Rewind."""
        self._i = 0

    def step(self, state: StateMsg) -> SourceOutput | None:
        """The next recorded command, or None after the last."""
        if self._i >= len(self._commands):
            return None
        c = self._commands[self._i]
        self._i += 1
        return SourceOutput(q=c.q, hand_cmd=c.hand_cmd, kp=c.kp, kd=c.kd)
