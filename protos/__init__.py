"""Contracts shared by every dreamctl service (joint order, frames, formats, APIs)."""

import os as _os

if "DISPLAY" not in _os.environ and "WAYLAND_DISPLAY" not in _os.environ:
    # MuJoCo picks its GL backend once, when it is first imported: on a headless machine make the
    # offscreen renders (GIFs of the sim robot, evaluation rollouts, reports) use EGL.
    _os.environ.setdefault("MUJOCO_GL", "egl")
