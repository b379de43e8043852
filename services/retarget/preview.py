"""Animated GIF previews: the (scaled) source skeleton beside the G1 keypoint skeleton (Pillow).

Each panel is an orthographic view of a z-up world: camera azimuth ``AZIMUTH_DEG`` from +x,
elevation ``ELEVATION_DEG``, centred on the panel's pelvis (so the ground grid, fixed in the
world, scrolls as the subject moves). Bones: left side blue, right side red, spine grey. The
source is scaled by the trajectory's ``meta["retarget_scale"]``, the factor the retargeter
applied, so that both skeletons have the robot's size and stand where the robot stands.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.human import HUMAN_JOINT_NAMES, HumanClip
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import frame_poses
from services.retarget.processing import FK_CHUNK_FRAMES

__all__ = [
    "AZIMUTH_DEG",
    "ELEVATION_DEG",
    "VIEW_CENTRE_Z_M",
    "VIEW_HEIGHT_M",
    "render_preview",
    "skeleton_edges",
]

AZIMUTH_DEG = -35.0
"""Camera azimuth from +x (the start heading) towards +y, degrees: a front-right view."""
ELEVATION_DEG = 15.0
"""Camera elevation above the horizon, degrees."""
VIEW_HEIGHT_M = 2.0
"""World height a panel shows, m (the G1 is 1.32 m tall)."""
VIEW_CENTRE_Z_M = 0.7
"""Height the camera looks at, m (about the G1's hips, so feet and head both show); it rises with
the pelvis above ``STANDING_PELVIS_M`` (climbing onto a box) so the body stays in view."""
STANDING_PELVIS_M = 0.8
"""Pelvis height of a standing G1 or scaled human, m (the G1's default stance: 0.75-0.79 m)."""
GRID_STEP_M = 0.5
"""Spacing of the ground grid, m."""
GRID_HALF_M = 2.0
"""The grid covers ± this around the pelvis, m."""

_EXTRA_PARENTS = {
    "left_toe": "left_foot",
    "right_toe": "right_foot",
    "left_hand": "left_wrist",
    "right_hand": "right_wrist",
    "head_top": "head",
}
_COLOURS = {"left": (40, 90, 220), "right": (215, 50, 50), "centre": (70, 70, 70)}
_BACKGROUND = (255, 255, 255)


def skeleton_edges(names: tuple[str, ...]) -> list[tuple[int, int]]:
    """Bones (parent index, child index) among ``names``: the SMPL tree, skipping absent joints."""
    edges = []
    for k, name in enumerate(names):
        if name in HUMAN_JOINT_NAMES:
            parent = emb.SMPL_PARENTS[HUMAN_JOINT_NAMES.index(name)]
            while parent >= 0 and HUMAN_JOINT_NAMES[parent] not in names:
                parent = emb.SMPL_PARENTS[parent]
            if parent >= 0:
                edges.append((names.index(HUMAN_JOINT_NAMES[parent]), k))
        elif _EXTRA_PARENTS.get(name) in names:
            edges.append((names.index(_EXTRA_PARENTS[name]), k))
    return edges


def _camera() -> tuple[np.ndarray, np.ndarray]:
    az, el = math.radians(AZIMUTH_DEG), math.radians(ELEVATION_DEG)
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    return right, up


def _panel(
    points: np.ndarray,
    names: tuple[str, ...],
    edges: list[tuple[int, int]],
    size: int,
    title: str,
    label: str,
) -> Image.Image:
    """Draw one frame of one skeleton: (J, 3) world points."""
    img = Image.new("RGB", (size, size), _BACKGROUND)
    draw = ImageDraw.Draw(img)
    right, up = _camera()
    centre = np.array(
        [points[0, 0], points[0, 1], VIEW_CENTRE_Z_M + max(0.0, points[0, 2] - STANDING_PELVIS_M)]
    )
    px = size / VIEW_HEIGHT_M

    def project(p: np.ndarray) -> tuple[float, float]:
        d = p - centre
        return size / 2 + px * float(d @ right), size / 2 - px * float(d @ up)

    x0 = math.floor((centre[0] - GRID_HALF_M) / GRID_STEP_M) * GRID_STEP_M
    y0 = math.floor((centre[1] - GRID_HALF_M) / GRID_STEP_M) * GRID_STEP_M
    n = int(2 * GRID_HALF_M / GRID_STEP_M) + 2
    for k in range(n):
        x, y = x0 + k * GRID_STEP_M, y0 + k * GRID_STEP_M
        a, b = (x, y0, 0.0), (x, y0 + (n - 1) * GRID_STEP_M, 0.0)
        draw.line([project(np.array(a)), project(np.array(b))], fill=(205, 205, 205), width=1)
        a, b = (x0, y, 0.0), (x0 + (n - 1) * GRID_STEP_M, y, 0.0)
        draw.line([project(np.array(a)), project(np.array(b))], fill=(205, 205, 205), width=1)
    shadow = points.copy()
    shadow[:, 2] = 0.0
    for i, j in edges:
        draw.line([project(shadow[i]), project(shadow[j])], fill=(225, 225, 225), width=3)
    for i, j in edges:
        side = (
            "left" if names[j].startswith("left") else "right" if names[j].startswith("right") else "centre"
        )
        draw.line([project(points[i]), project(points[j])], fill=_COLOURS[side], width=3)
    for p in points:
        x, y = project(p)
        draw.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=(20, 20, 20))
    draw.text((6, 4), title, fill=(0, 0, 0))
    draw.text((6, size - 16), label, fill=(0, 0, 0))
    return img


def _load_source(traj: RobotTrajectory, source: Path | None, fmt: str | None) -> HumanClip | None:
    from services.retarget.formats import get_format, read_clips

    meta = dict(traj.meta)
    if source is None and isinstance(meta.get("source_path"), str) and Path(meta["source_path"]).is_file():
        source = Path(meta["source_path"])
    if source is None:
        return None
    fmt = fmt or meta.get("format") or (traj.source.split(":", 1)[0] if ":" in traj.source else None)
    if fmt is None:
        raise InvalidInput("source_format", "cannot tell the source's format; pass --source-format")
    if get_format(fmt).kind != "human":
        return None
    clips = [c for c in read_clips(fmt, source) if isinstance(c, HumanClip)]
    named = [c for c in clips if c.name == meta.get("name")]
    return (named or clips)[0] if clips else None


def render_preview(
    file: Path,
    out: Path,
    *,
    source: Path | None = None,
    source_format: str | None = None,
    fps: float = 20.0,
    size: int = 320,
    max_frames: int = 400,
) -> Path:
    """Render a RobotTrajectory (and its source clip, if found) as an animated GIF.

    Args:
        file: RobotTrajectory ``.npz``.
        out: Output ``.gif``.
        source: The human clip file it was retargeted from; default ``meta["source_path"]``.
        source_format: Format of ``source``; default ``meta["format"]`` or the ``source`` prefix.
        fps: GIF frame rate (the trajectory is resampled to it).
        size: Panel width and height, px.
        max_frames: The GIF stops after this many frames.

    Returns:
        ``out``. The GIF has ``min(floor(duration · fps) + 1, max_frames)`` frames.
    """
    if not (fps > 0 and size >= 64 and max_frames >= 1):
        raise InvalidInput("preview", "need fps > 0, size >= 64, max_frames >= 1")
    traj = RobotTrajectory.load(file).resample(fps)
    frames = tuple(f for _, f in emb.FEATURE_KEYPOINTS)
    robot, _ = frame_poses(frames, traj.root_pos, traj.root_quat, traj.joint_pos, chunk=FK_CHUNK_FRAMES)
    names = emb.FEATURE_KEYPOINT_NAMES
    clip = _load_source(traj, source, source_format)
    human = None
    scale = float(traj.meta.get("retarget_scale", 1.0))
    if clip is not None:
        human = clip.resample(fps).positions * scale
    n = min(traj.num_frames, max_frames)
    images = []
    for t in range(n):
        label = f"frame {t + 1}/{n}  {t / fps:5.2f} s"
        panels = [_panel(robot[t], names, skeleton_edges(names), size, "G1 keypoints", label)]
        if human is not None and clip is not None:
            h = human[min(t, len(human) - 1)]
            panels.insert(
                0,
                _panel(
                    h, clip.joint_names, skeleton_edges(clip.joint_names), size, f"source x{scale:.2f}", label
                ),
            )
        image = Image.new("RGB", (size * len(panels), size), _BACKGROUND)
        for k, panel in enumerate(panels):
            image.paste(panel, (k * size, 0))
        images.append(image)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return out
