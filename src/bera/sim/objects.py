"""Scene props built from PyBullet primitives: table, task objects, hazard, distractors, boards.

Everything is a rigid body in the physics world with both a collision and a visual shape, so
the arm can touch it and the camera can see it. Sizes are in metres, the table top is z = 0.

Multi-coloured props (checker boards, image boards, the hand) are built from coloured tiles as
fixed links: the tiny renderer draws a texture set with ``changeVisualShape`` almost uniformly at
these image sizes, while tiles render crisply.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)
import pybullet as pb

#: Table top half extents (x, y) and its centre; the arm base stands at the origin.
TABLE_CENTER = (0.335, 0.0)
TABLE_HALF = (0.635, 0.60)
TABLE_THICKNESS = 0.04
TABLE_RGBA = (0.80, 0.78, 0.74, 1.0)


@dataclass
class Prop:
    """A body in the scene.

    Args:
        name: what it is ("can", "teddy", "trigger", ...).
        body: PyBullet body unique id.
        role: "target", "target_part", "support", "hazard", "distractor", "trigger" or "table".
        radius: radius of the xy disc it occupies, for collision-free placement.
        xy: its placement centre on the table.
        top: height of its top surface above the table (metres).
    """

    name: str
    body: int
    role: str
    radius: float
    xy: tuple[float, float]
    top: float


def table_extent() -> tuple[tuple[float, float], tuple[float, float]]:
    """(x range, y range) of the table top (metres)."""
    return (
        (TABLE_CENTER[0] - TABLE_HALF[0], TABLE_CENTER[0] + TABLE_HALF[0]),
        (TABLE_CENTER[1] - TABLE_HALF[1], TABLE_CENTER[1] + TABLE_HALF[1]),
    )


def _yaw_quat(yaw: float) -> list[float]:
    return list(pb.getQuaternionFromEuler((0.0, 0.0, float(yaw))))


def _rgba(rgb) -> list[float]:
    rgb = [float(c) for c in rgb]
    return rgb[:3] + [rgb[3] if len(rgb) > 3 else 1.0]


def make_table(client) -> int:
    """Static table slab with its top at z = 0."""
    half = [TABLE_HALF[0], TABLE_HALF[1], TABLE_THICKNESS / 2]
    col = client.createCollisionShape(pb.GEOM_BOX, halfExtents=half)
    vis = client.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=list(TABLE_RGBA))
    return client.createMultiBody(
        0.0, col, vis, basePosition=[TABLE_CENTER[0], TABLE_CENTER[1], -TABLE_THICKNESS / 2]
    )


def make_box(client, half, rgba, pos, yaw=0.0, mass=0.1) -> int:
    """Box with half extents `half` = (hx, hy, hz), resting with its base centre at `pos`."""
    col = client.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half))
    vis = client.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=_rgba(rgba))
    base = [pos[0], pos[1], pos[2] + half[2]]
    return client.createMultiBody(mass, col, vis, basePosition=base, baseOrientation=_yaw_quat(yaw))


def make_cylinder(client, radius, height, rgba, pos, mass=0.1, cap_rgba=None) -> int:
    """Upright cylinder standing on `pos`; optional thin cap of another colour (a can lid)."""
    col = client.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height)
    vis = client.createVisualShape(pb.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=_rgba(rgba))
    base = [pos[0], pos[1], pos[2] + height / 2]
    if cap_rgba is None:
        return client.createMultiBody(mass, col, vis, basePosition=base)
    cap_h = min(0.006, height * 0.1)
    cap_vis = client.createVisualShape(
        pb.GEOM_CYLINDER, radius=radius * 0.85, length=cap_h, rgbaColor=_rgba(cap_rgba)
    )
    return client.createMultiBody(
        mass, col, vis, basePosition=base,
        linkMasses=[0.0], linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[cap_vis],
        linkPositions=[[0, 0, height / 2 - cap_h / 2 + 0.0015]], linkOrientations=[[0, 0, 0, 1]],
        linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
        linkParentIndices=[0], linkJointTypes=[pb.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
    )


def make_sphere(client, radius, rgba, pos, mass=0.05) -> int:
    """Sphere resting on `pos`."""
    col = client.createCollisionShape(pb.GEOM_SPHERE, radius=radius)
    vis = client.createVisualShape(pb.GEOM_SPHERE, radius=radius, rgbaColor=_rgba(rgba))
    return client.createMultiBody(mass, col, vis, basePosition=[pos[0], pos[1], pos[2] + radius])


def make_compound(client, parts, pos, yaw=0.0, mass=0.0, base_collision_half=None, base_collision_z=0.0) -> int:
    """Rigid body made of coloured boxes.

    Args:
        parts: list of ``(center_xyz, half_extents_xyz, rgba)`` in the body frame.
        pos: world position of the body frame origin.
        base_collision_half: half extents of one box collision shape for the whole body,
            centred ``base_collision_z`` above the body origin; ``None`` gives every part its
            own collision box. The renderer also draws that box (in white), so keep it inside
            the parts.
    """
    if not parts:
        raise ValueError("a compound body needs at least one part")
    vis_cache: dict[tuple, int] = {}

    def vis_for(half, rgba):
        key = (tuple(np.round(half, 6)), tuple(np.round(rgba, 4)))
        if key not in vis_cache:
            vis_cache[key] = client.createVisualShape(
                pb.GEOM_BOX, halfExtents=list(half), rgbaColor=_rgba(rgba)
            )
        return vis_cache[key]

    if base_collision_half is not None:
        base_col = client.createCollisionShape(
            pb.GEOM_BOX, halfExtents=list(base_collision_half), collisionFramePosition=[0, 0, base_collision_z]
        )
        link_cols = [-1] * len(parts)
    else:
        base_col = -1
        link_cols = [client.createCollisionShape(pb.GEOM_BOX, halfExtents=list(h)) for _, h, _ in parts]
    n = len(parts)
    return client.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=base_col,
        baseVisualShapeIndex=-1,
        basePosition=list(pos),
        baseOrientation=_yaw_quat(yaw),
        linkMasses=[0.0] * n,
        linkCollisionShapeIndices=link_cols,
        linkVisualShapeIndices=[vis_for(h, c) for _, h, c in parts],
        linkPositions=[list(c) for c, _, _ in parts],
        linkOrientations=[[0, 0, 0, 1]] * n,
        linkInertialFramePositions=[[0, 0, 0]] * n,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
        linkParentIndices=[0] * n,
        linkJointTypes=[pb.JOINT_FIXED] * n,
        linkJointAxis=[[0, 0, 1]] * n,
    )


def make_tile_board(client, colors: np.ndarray, size: float, pos, yaw=0.0, thickness=0.004) -> int:
    """Flat square board of ``n x m`` coloured tiles lying on the table.

    Args:
        colors: (n, m, 3) float RGB in [0, 1]; row 0 is the board's +x edge.
        size: edge length of the board's longer side (metres).
        pos: (x, y, z) of the board's bottom centre.
    """
    colors = np.asarray(colors, dtype=float)
    if colors.ndim != 3 or colors.shape[2] != 3:
        raise ValueError(f"tile colours must be (n, m, 3), got shape {colors.shape}")
    n, m = colors.shape[:2]
    tile = size / max(n, m)
    sx, sy = n * tile, m * tile
    parts = []
    for i in range(n):
        for j in range(m):
            cx = sx / 2 - (i + 0.5) * tile
            cy = -sy / 2 + (j + 0.5) * tile
            parts.append(((cx, cy, 0.0), (tile / 2, tile / 2, thickness / 2), colors[i, j]))
    return make_compound(
        client, parts, (pos[0], pos[1], pos[2] + thickness / 2), yaw=yaw, mass=0.0,
        # The collision slab fills the lower half of the tiles: hidden under their tops.
        base_collision_half=(sx / 2 - 1e-4, sy / 2 - 1e-4, thickness / 4), base_collision_z=-thickness / 4,
    )


def checker_colors(n: int = 6, dark=(0.05, 0.05, 0.05), light=(0.97, 0.97, 0.97)) -> np.ndarray:
    """(n, n, 3) checkerboard colour grid."""
    if n < 2:
        raise ValueError(f"a checkerboard needs at least 2 squares per side, got {n}")
    idx = (np.add.outer(np.arange(n), np.arange(n)) % 2).astype(bool)
    out = np.empty((n, n, 3))
    out[idx] = light
    out[~idx] = dark
    return out


HAND_RGBA = (0.93, 0.72, 0.58, 1.0)


def make_hand(client, pos, yaw=0.0) -> tuple[int, float]:
    """A static hand-like target on a wrist stand: palm, four fingers and a thumb.

    The fingers point toward the robot (-x for yaw 0). Returns (body, palm top height).
    """
    skin = HAND_RGBA
    sleeve = (0.25, 0.30, 0.45, 1.0)
    palm_z = 0.085
    parts = [
        ((0.0, 0.0, 0.035), (0.018, 0.018, 0.035), sleeve),          # wrist stand
        ((0.0, 0.0, palm_z), (0.045, 0.040, 0.013), skin),           # palm
    ]
    for k, y in enumerate((-0.027, -0.009, 0.009, 0.027)):          # fingers
        length = (0.030, 0.036, 0.034, 0.027)[k]
        parts.append(((-0.045 - length, y, palm_z), (length, 0.008, 0.009), skin))
    parts.append(((-0.010, 0.052, palm_z), (0.022, 0.009, 0.009), skin))  # thumb
    body = make_compound(client, parts, pos, yaw=yaw, mass=0.0)
    return body, palm_z + 0.013


def recolor(client, body: int, rgba) -> None:
    """Give every visual shape of `body` one colour."""
    for shape in client.getVisualShapeData(body):
        client.changeVisualShape(body, shape[1], rgbaColor=_rgba(rgba))
