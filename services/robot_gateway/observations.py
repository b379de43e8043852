"""Build the policy observation from the newest robot state, term by term, as the trainer does.

The term functions are the shared ones of :mod:`protos.observations` (the trainer's env calls the
same functions on its N simulated robots); this module only adapts one :class:`StateMsg` (plus
the last action, the episode clock of an autonomous policy and, for reference-tracking policies,
the reference played in time) to their inputs. The layout (order, scale, clip) comes from the
policy metadata.

The episode clock: build ``k`` after :meth:`ObservationBuilder.reset` (the ``k``-th control
period of ``running``, from 0) observes ``t = k / control_hz`` and, with a ``clock`` term, the
phase ``episode_phase(t, task_command.episode_s)`` (``protos.observations``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protos import observations as shared
from protos.errors import InvalidInput
from protos.policy import REFERENCE_TERMS, PolicyMetadata
from protos.reference_motion import ReferenceMotion
from protos.robot import StateMsg

__all__ = [
    "TERMS",
    "ObsInputs",
    "ObservationBuilder",
    "base_ang_vel",
    "base_quat",
    "clock",
    "hand_state",
    "joint_pos_rel",
    "joint_vel_rel",
    "last_action",
    "object_pose_b",
    "projected_gravity",
]


@dataclass(frozen=True)
class ObsInputs:
    """What an observation term may read.

    Attributes:
        state: The newest robot state.
        last_action: (action_dim,) the previous raw policy output (zeros before the first).
        default_joint_pos: (29,) the policy's default pose, rad.
        reference: The reference motion and the frame reached in it, or None.
        phase: The episode clock phase t / T in [0, 1], or None (no ``clock`` term).
    """

    state: StateMsg
    last_action: np.ndarray
    default_joint_pos: np.ndarray
    reference: tuple[ReferenceMotion, int] | None = None
    phase: float | None = None

    def sources(self) -> shared.ObsSources:
        """The shared term inputs of this state."""
        s = self.state
        window = None if self.reference is None else self.reference[0].window(self.reference[1])
        return shared.ObsSources(
            imu_quat=s.imu_quat,
            gyro=s.gyro,
            q=s.q,
            dq=s.dq,
            hand_state=s.hand_state,
            object_pose=s.object_pose,
            last_action=self.last_action,
            default_joint_pos=self.default_joint_pos,
            reference=window,
            phase=None if self.phase is None else np.asarray(self.phase),
        )


def _adapt(fn: Callable[[shared.ObsSources], np.ndarray]) -> Callable[[ObsInputs], np.ndarray]:
    def term(x: ObsInputs) -> np.ndarray:
        return fn(x.sources())

    term.__name__ = fn.__name__
    term.__doc__ = fn.__doc__
    return term


TERMS: dict[str, Callable[[ObsInputs], np.ndarray]] = {name: _adapt(fn) for name, fn in shared.TERMS.items()}
"""The shared terms, taking one robot's :class:`ObsInputs`."""
base_ang_vel = TERMS["base_ang_vel"]
projected_gravity = TERMS["projected_gravity"]
base_quat = TERMS["base_quat"]
joint_pos_rel = TERMS["joint_pos_rel"]
joint_vel_rel = TERMS["joint_vel_rel"]
last_action = TERMS["last_action"]
hand_state = TERMS["hand_state"]
object_pose_b = TERMS["object_pose_b"]
clock = TERMS["clock"]


class ObservationBuilder:
    """Concatenate the metadata's observation terms into one float32 vector."""

    def __init__(self, meta: PolicyMetadata, reference: ReferenceMotion | None = None) -> None:
        """Prepare the layout of ``meta``.

        Args:
            meta: The policy metadata.
            reference: The motion a reference-tracking policy follows (its ``reference.npz``),
                resampled to the control rate; played one frame per :meth:`build`.

        Raises:
            InvalidInput: A term is unknown, reference terms without a reference, or a ``clock``
                term without ``task_command.episode_s``.
        """
        shared.check_layout(meta.observation)
        needs = [t.name for t in meta.observation if t.name in REFERENCE_TERMS]
        if needs and reference is None:
            raise InvalidInput("reference", f"observation terms {needs} need the policy's reference motion")
        self.obs_dim = meta.obs_dim
        self.terms = list(meta.observation)
        self.default_joint_pos = np.asarray(meta.default_joint_pos, dtype=np.float64)
        self.reference = reference if needs else None
        self.dt = 1.0 / meta.control_hz
        """Control period, s: the episode clock's step."""
        has_clock = any(t.name == "clock" for t in meta.observation)
        if has_clock and meta.task_command is None:
            raise InvalidInput("metadata.task_command", "a clock observation needs task_command.episode_s")
        self.episode_s = meta.task_command.episode_s if has_clock and meta.task_command else None
        """T of the ``clock`` term, s, or None without one."""
        self.frame = 0
        """Builds since :meth:`reset`: the reference frame and the clock step the next
        :meth:`build` observes (t = frame / control_hz)."""
        self._layout: list[tuple[str, slice]] = []
        start = 0
        for term in meta.observation:
            self._layout.append((term.name, slice(start, start + term.size)))
            start += term.size

    @property
    def layout(self) -> list[tuple[str, slice]]:
        """``(name, slice)`` of every term in the vector."""
        return list(self._layout)

    def reset(self) -> None:
        """Restart the reference from its first frame and the episode clock from 0."""
        self.frame = 0

    @property
    def t_s(self) -> float:
        """Episode time the next :meth:`build` observes, s."""
        return self.frame * self.dt

    def phase(self) -> float | None:
        """The clock phase the next :meth:`build` observes, or None without a ``clock`` term."""
        if self.episode_s is None:
            return None
        return float(shared.episode_phase(self.t_s, self.episode_s))

    def build(self, state: StateMsg, last_action: np.ndarray) -> np.ndarray:
        """The observation (obs_dim,) float32 for ``state``; advances the reference and clock by one step.

        Raises:
            ValueError: A term produced the wrong number of values.
        """
        ref = None if self.reference is None else (self.reference, self.frame)
        action = np.asarray(last_action, dtype=np.float64)
        inputs = ObsInputs(state, action, self.default_joint_pos, ref, self.phase())
        obs = shared.build_observation(self.terms, inputs.sources())
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"observation has shape {obs.shape}, metadata says ({self.obs_dim},)")
        self.frame += 1
        return obs
