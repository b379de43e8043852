"""The G1 physics every simulation shares: trainer env, evaluation and sim robot.

One place for the facts that must not differ between where a policy is trained and where it is
run (issue 16): the model file, the physics rate, the locked waist, the actuators of the locked
joints, contact friction and the mass properties of resized boxes.

- **Physics rate**: :data:`PHYSICS_DT` (200 Hz: DESIGN.md's RL facts; mjlab's G1 uses 0.005 s).
- **Locked waist**: on the real G1 in the 27-DoF mode waist roll and pitch are locked (paper
  §III-C "Action Space" and "Sim2Real Deployment"). Here each is held at 0 rad by a ``joint``
  equality constraint (``lock_<joint>``, active by default, :data:`LOCK_SOLREF` /
  :data:`LOCK_SOLIMP`), and its actuator is given zero gain so no command drives it. The
  29-joint ``qpos`` layout stays.
  A ``mujoco.rollout`` control vector with ``mjSTATE_EQ_ACTIVE`` overwrites every equality's
  activation each step: it must carry ``model.eq_active0`` for the lock equalities
  (:func:`lock_equalities` lists their ids).
- **Friction**: the Menagerie ``scene_mjx.xml`` disables the robot's geom-geom contacts and
  lists explicit ``<pair>`` contacts (feet-floor and others) whose own friction overrides the
  geoms'; :func:`scale_friction` scales both.
- **Boxes**: :func:`set_box` resizes a box geom and gives its body the mass and inertia MuJoCo
  would have compiled for that size.

MuJoCo is imported inside the functions (as in ``protos.embodiment``), so the CLI reads
:data:`PHYSICS_HZ` without loading it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from protos.embodiment import LOCKED_WAIST_JOINTS, load_spec

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = [
    "DEFAULT_DENSITY",
    "LOCK_SOLIMP",
    "LOCK_SOLREF",
    "PHYSICS_DT",
    "PHYSICS_HZ",
    "box_inertia",
    "load_g1_scene_spec",
    "lock_equalities",
    "locked_actuators",
    "scale_friction",
    "set_box",
]

PHYSICS_DT = 0.005
"""Physics (and PD) step of every G1 simulation, s: 200 Hz (DESIGN.md, RL: "50 Hz, 200 Hz
physics"; mjlab's G1 uses 0.005; the paper states no rate)."""
PHYSICS_HZ = 1.0 / PHYSICS_DT
""":data:`PHYSICS_DT` as a rate, Hz."""
LOCK_SOLREF = (2.0 * PHYSICS_DT, 1.0)
"""solref (time constant s, damping ratio) of the waist lock: the stiffest MuJoCo accepts at
:data:`PHYSICS_DT` (a time constant below two timesteps is clamped), critically damped."""
LOCK_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""solimp of the waist lock: impedance 0.99–0.999 (MuJoCo's default 0.9–0.95 lets a constraint
give way by 5–10 % of the unconstrained acceleration)."""
DEFAULT_DENSITY = 1000.0
"""MuJoCo's default geom density, kg/m³: what a geom without ``mass`` compiles with."""
LOCK_PREFIX = "lock_"


def load_g1_scene_spec(timestep: float = PHYSICS_DT) -> mujoco.MjSpec:
    """The Menagerie G1 on a flat floor (``scene_mjx.xml``) with the waist locked.

    Args:
        timestep: Physics step, s (default: :data:`PHYSICS_DT`).

    Returns:
        An editable spec: the extra URDF frames as sites (``protos.embodiment.load_spec``), the
        timestep set, and one active ``joint`` equality ``lock_<joint>`` per locked waist joint.
    """
    import mujoco

    spec = load_spec("mjx", scene=True)
    spec.option.timestep = timestep
    for name in LOCKED_WAIST_JOINTS:
        spec.add_equality(
            name=f"{LOCK_PREFIX}{name}",
            type=mujoco.mjtEq.mjEQ_JOINT,
            objtype=mujoco.mjtObj.mjOBJ_JOINT,
            name1=name,
            data=[0.0] * mujoco.mjNEQDATA,  # polycoef: q = qpos0 (0) + 0
            solref=list(LOCK_SOLREF),
            solimp=list(LOCK_SOLIMP),
            active=True,
        )
    return spec


def lock_equalities(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the waist-lock equalities of a model built from :func:`load_g1_scene_spec`.

    Raises:
        ValueError: The model has no lock equality for one of the locked joints.
    """
    import mujoco

    ids = [
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"{LOCK_PREFIX}{n}")
        for n in LOCKED_WAIST_JOINTS
    ]
    if min(ids) < 0:
        raise ValueError("model has no waist-lock equalities (build it from load_g1_scene_spec)")
    return np.array(ids)


def locked_actuators(model: mujoco.MjModel) -> np.ndarray:
    """Actuator ids of the locked waist joints (to be given zero gain: no command drives them)."""
    import mujoco

    return np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in LOCKED_WAIST_JOINTS])


def scale_friction(model: mujoco.MjModel, base: mujoco.MjModel, scale: float) -> None:
    """Set the sliding friction of every geom and every contact pair to ``scale`` × ``base``'s.

    A ``<pair>`` contact uses the pair's friction, not its geoms' (the G1's feet-floor contacts
    are pairs), so both are scaled: the tangential coefficients of the pairs (``pair_friction``
    columns 0-1; torsional and rolling act only with condim > 3, unused here) and the sliding
    coefficient of the geoms (``geom_friction`` column 0, what contacts outside pairs combine).

    Args:
        model: The model to edit in place.
        base: A model of the same scene with the nominal frictions (left unchanged).
        scale: Friction scale.
    """
    model.geom_friction[:, 0] = base.geom_friction[:, 0] * scale
    model.pair_friction[:, :2] = base.pair_friction[:, :2] * scale


def box_inertia(half: np.ndarray, mass: float) -> np.ndarray:
    """(3,) principal moments of a solid box about its centre, along its own axes, kg·m².

    ``I_x = m/12 (b² + c²)`` and so on, for full extents ``a, b, c = 2·half``.

    Args:
        half: (3,) half extents (MuJoCo's box ``size``), m.
        mass: Mass, kg.
    """
    a2 = (2.0 * np.asarray(half, dtype=np.float64)) ** 2
    return mass / 12.0 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])


def set_box(model: mujoco.MjModel, geom: int, half: np.ndarray, mass: float | None = None) -> None:
    """Resize box ``geom`` and give its body the mass properties MuJoCo compiles for that box.

    The geom must be its body's only geom, at the body origin and unrotated (a scene object).
    Sets the geom's size, bounding radius and AABB, and the body's mass, inertia (along the body
    axes) and ``ipos``/``iquat``. Then call ``mujoco.mj_setConst`` once (after all boxes) for
    what derives from masses: subtree masses and the inverse weights that scale constraint
    softness. ``mj_setConst`` also recomputes every weld's relative pose from ``qpos0``: set a
    weld's pose (``eq_data``) after it, not before.

    Args:
        model: The model to edit in place.
        geom: Box geom id.
        half: (3,) new half extents, m.
        mass: The body's mass, kg; None: :data:`DEFAULT_DENSITY` × volume (as compiled).

    Raises:
        ValueError: ``geom`` is not a lone, centred, unrotated box.
    """
    import mujoco

    body = int(model.geom_bodyid[geom])
    lone = int(model.body_geomnum[body]) == 1
    centred = np.allclose(model.geom_pos[geom], 0.0) and np.allclose(model.geom_quat[geom], [1, 0, 0, 0])
    if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_BOX or not lone or not centred:
        raise ValueError(f"geom {geom} is not the only, centred, unrotated box of its body")
    half = np.asarray(half, dtype=np.float64)
    m = DEFAULT_DENSITY * float(np.prod(2.0 * half)) if mass is None else float(mass)
    model.geom_size[geom] = half
    model.geom_rbound[geom] = float(np.linalg.norm(half))
    model.geom_aabb[geom, 3:] = half
    model.body_mass[body] = m
    model.body_inertia[body] = box_inertia(half, m)
    model.body_ipos[body] = 0.0
    model.body_iquat[body] = [1.0, 0.0, 0.0, 0.0]
