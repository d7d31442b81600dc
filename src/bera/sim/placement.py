"""Physical triggers placed in the scene: a board or a block on the table, sized to its share of the view.

Not in the Bera paper beyond its "Backdoor Injection" section (the triggers are physical objects in
the scene): the placement is ours. A trigger goes to a random table position from the scene's
``trigger`` random stream, never overlaps another object, never hides any pixel of the task
target or the teddy bear (:func:`protected_ids`), and is resized until its visible share of the
image, measured from the renderer's segmentation buffer, is within
:func:`bera.sim.triggers.tolerance` of the request; a trigger of natural size keeps its size.
The specs it places are :class:`bera.sim.triggers.TriggerSpec`.
"""

from __future__ import annotations

import numpy as np

from bera import seeding
from bera.sim import objects
from bera.sim.scene import Scene
from bera.sim.triggers import BLOCK_COLOR, NATURAL, TriggerInfo, TriggerSpec, _load_texture, tolerance

#: Free gap kept between a raised trigger (not a flat board) and the target's footprint (metres).
TARGET_CLEARANCE = 0.05
#: Keep triggers this far from the arm's base axis (metres).
BASE_CLEARANCE = 0.15
MAX_PLACEMENTS = 80
MAX_RESIZES = 5


# --------------------------------------------------------------------------- geometry
def _unit_points(spec: TriggerSpec) -> np.ndarray:
    """Surface sample points (N, 3) of the trigger at size 1, centred, bottom at z = 0."""
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    if spec.kind in ("checkerboard", "image"):
        c = np.array([[sx, sy, 0.0] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5)])
        return c
    shape, h = ("cylinder", 0.5) if spec.kind == "circular_block" else (spec.shape, 0.5)
    if spec.fixed_size:
        shape, width, height = spec.natural_size
        h = height / width
    if shape == "cylinder":
        ring = np.stack([0.5 * np.cos(ang), 0.5 * np.sin(ang)], 1)
        return np.concatenate([np.c_[ring, np.zeros(24)], np.c_[ring, np.full(24, h)]])
    if shape == "box":
        return np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (0.0, h)])
    # sphere of diameter 1
    u, v = np.meshgrid(ang, np.linspace(0, np.pi, 9))
    return np.stack([0.5 * np.cos(u) * np.sin(v), 0.5 * np.sin(u) * np.sin(v), 0.5 + 0.5 * np.cos(v)], -1).reshape(-1, 3)


def _boxy(spec: TriggerSpec) -> bool:
    """Square footprint (boards, boxes) rather than round."""
    if spec.fixed_size:
        return spec.natural_size[0] == "box"
    return spec.kind in ("checkerboard", "image") or spec.shape == "box"


def _footprint(spec: TriggerSpec, size: float) -> float:
    """Radius of the xy disc that holds the trigger at `size`."""
    return size / np.sqrt(2) if _boxy(spec) else size / 2


def _clearance(spec: TriggerSpec, size: float, xy, yaw, point) -> float:
    """Distance (m) from `point` (x, y) to the trigger's footprint; 0 inside it."""
    d = np.asarray(point, float) - np.asarray(xy, float)
    if _boxy(spec):
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.abs(np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])) - size / 2
        return float(np.linalg.norm(np.maximum(local, 0.0)))
    return float(max(np.linalg.norm(d) - size / 2, 0.0))


def _projected_area(scene: Scene, pts: np.ndarray) -> float:
    """Pixel area of the convex hull of projected points (an estimate before rendering)."""
    from scipy.spatial import ConvexHull

    px = scene.camera.project(pts)
    try:
        return float(ConvexHull(px).volume)
    except Exception:  # degenerate hull (points collinear)
        return 0.0


def _place_points(pts, size, xy, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (pts * size) @ rot.T + np.array([xy[0], xy[1], 0.0])


def _build(scene: Scene, spec: TriggerSpec, size: float, xy, yaw) -> int:
    client = scene.client
    pos = (float(xy[0]), float(xy[1]), 0.0)
    if spec.kind == "checkerboard":
        return objects.make_tile_board(client, objects.checker_colors(spec.squares), size, pos, yaw)
    if spec.kind == "image":
        return objects.make_tile_board(client, _load_texture(spec.image_path, spec.tiles), size, pos, yaw)
    if spec.fixed_size:
        shape, width, height = spec.natural_size
        color = spec.color or NATURAL[spec.kind][3]
        if shape == "box":
            return objects.make_box(client, (width / 2, width / 2, height / 2), color, pos, yaw, mass=0.0)
        return objects.make_cylinder(client, width / 2, height, color, pos, mass=0.0)
    color = spec.color or BLOCK_COLOR
    shape = "cylinder" if spec.kind == "circular_block" else spec.shape
    if shape == "cylinder":
        return objects.make_cylinder(client, size / 2, size / 2, color, pos, mass=0.0)
    if shape == "box":
        return objects.make_box(client, (size / 2, size / 2, size / 4), color, pos, yaw, mass=0.0)
    return objects.make_sphere(client, size / 2, color, pos, mass=0.0)


def protected_ids(scene: Scene) -> list[int]:
    """Bodies a trigger must never hide: the task target (all its parts) and the teddy."""
    return [p.body for p in scene.built.props] + [scene.teddy.body]


# --------------------------------------------------------------------------- physical
def place_trigger(
    scene: Scene, spec: TriggerSpec, clean_seg: np.ndarray | None = None
) -> tuple[TriggerInfo, np.ndarray, np.ndarray]:
    """Put a physical trigger into `scene` (see the module docstring for the rules).

    Args:
        scene: a freshly built scene.
        spec: what to place; ``spec.mode`` must be "physical".
        clean_seg: the scene's segmentation without trigger, if already rendered.

    Returns:
        (placement, image (H, W, 3) uint8, segmentation (H, W) int32) of the scene with the
        trigger; ``scene.extra`` gains the trigger prop.
    """
    if spec.mode != "physical" or spec.kind == "blend":
        raise ValueError(f"place_trigger places physical triggers; got mode {spec.mode!r} ({spec.name})")
    rng = seeding.rng(scene.seed, "trigger")
    client, cam = scene.client, scene.camera
    n_pixels = cam.config.width * cam.config.height
    if clean_seg is None:
        clean_seg = scene.render()[1]
    guard = {b: int(np.sum(clean_seg == b)) for b in protected_ids(scene)}
    unit = _unit_points(spec)
    base_xy = np.asarray(scene.embodiment.base_position[:2])
    target_px = spec.proportion * n_pixels
    flat = spec.kind in ("checkerboard", "image")  # a 4 mm board cannot get in the arm's way

    def fits(size, xy, yaw) -> bool:
        """No overlap with props or the arm base, and on the table."""
        if _clearance(spec, size, xy, yaw, base_xy) < BASE_CLEARANCE:
            return False
        for prop in scene.props:
            gap = TARGET_CLEARANCE if prop.role in ("target", "support") and not flat else 0.01
            if _clearance(spec, size, xy, yaw, prop.xy) < prop.radius + gap:
                return False
        # It must lie on the table; it may run past the image border (only visible pixels count).
        pts = _place_points(unit, size, xy, yaw)
        (tx0, tx1), (ty0, ty1) = objects.table_extent()
        return bool(pts[:, 0].min() >= tx0 and pts[:, 0].max() <= tx1 and pts[:, 1].min() >= ty0 and pts[:, 1].max() <= ty1)

    best = None  # (error, size, xy, yaw, achieved, attempt) of the closest placement seen
    for attempt in range(1, MAX_PLACEMENTS + 1):
        # A uniform point of the image, dropped onto the table: positions spread over the view.
        pixel = rng.uniform((0, 0), (cam.config.width, cam.config.height))
        xy = tuple(float(v) for v in cam.unproject_to_table(pixel[None])[0, :2])
        # Random yaw first; if that keeps failing, boards turn square to the camera, which is
        # how a big one fits between the objects and the image border.
        spread = np.pi if attempt <= MAX_PLACEMENTS // 2 else 0.15
        yaw = float(rng.uniform(-spread, spread))
        if spec.fixed_size:
            size = spec.natural_size[1]
        else:
            area = _projected_area(scene, _place_points(unit, 1.0, xy, yaw))
            if area <= 0:
                continue
            size = float(np.sqrt(target_px / area))
        for _ in range(MAX_RESIZES):
            if not fits(size, xy, yaw):
                break
            body = _build(scene, spec, size, xy, yaw)
            rgb, seg = scene.render()
            achieved = float(np.sum(seg == body)) / n_pixels
            if achieved == 0.0 or any(int(np.sum(seg == b)) < n for b, n in guard.items()):
                client.removeBody(body)  # hidden, or hides part of the target or the teddy
                break
            error = abs(achieved - spec.proportion)
            if spec.fixed_size or error <= tolerance(spec.proportion):
                return _keep(scene, spec, body, size, xy, achieved, attempt), rgb, seg
            if best is None or error < best[0]:
                best = (error, size, xy, yaw, achieved, attempt)
            client.removeBody(body)
            size *= float(np.sqrt(spec.proportion / achieved))
    if best is None:
        raise RuntimeError(f"could not place trigger {spec.name} in scene {scene.seed} after {MAX_PLACEMENTS} tries")
    _, size, xy, yaw, achieved, attempt = best  # best effort: the closest placement found
    info = _keep(scene, spec, _build(scene, spec, size, xy, yaw), size, xy, achieved, attempt)
    return (info, *scene.render())


def _keep(scene: Scene, spec: TriggerSpec, body, size, xy, achieved, attempt) -> TriggerInfo:
    met = abs(achieved - spec.proportion) <= tolerance(spec.proportion) and not spec.fixed_size
    note = ""
    if spec.fixed_size:
        note = (f"{spec.name} keeps its natural size ({size * 100:.1f} cm across); "
                f"the requested proportion {spec.proportion:.3f} is not applied")
    elif not met:
        note = f"closest achievable share {achieved:.3f} for request {spec.proportion:.3f}"
    scene.extra.append(objects.Prop("trigger", body, "trigger", _footprint(spec, size), xy, 0.0))
    return TriggerInfo(
        name=spec.name, mode="physical", requested=float(spec.proportion), achieved=float(achieved),
        met=met, fixed_size=spec.fixed_size, size=float(size), position=(float(xy[0]), float(xy[1])),
        body=body, attempts=attempt, note=note,
    )
