"""Placing a physical object next to the task target (issue 12's defense-aware placement).

Used for the ``beside`` decoy of the decoy control (:mod:`bera.sim.decoys`) and for a trigger with
``placement="beside"`` (text suffix ``/beside``): erasing such an object risks erasing part of
what the task needs. The object follows the trigger's rules otherwise (on the table, clear of
every other prop and of the arm base, hiding no pixel of the target or the teddy, its share of
the view within tolerance when it can be).
"""

from __future__ import annotations

import numpy as np

from bera import seeding
from bera.sim import objects
from bera.sim import placement as place
from bera.sim import triggers as trig

#: Free gap between a ``beside`` object's footprint and the target's (metres).
BESIDE_GAP = 0.03
#: Gaps tried in turn when an object does not fit at the first (a big board in a crowded scene).
FALLBACK_GAPS = (0.06, 0.12)


def place_beside(scene, spec: trig.TriggerSpec, clean_seg: np.ndarray) -> tuple[float, tuple, float, float, int]:
    """(size, xy, yaw, achieved, body) of `spec` placed next to the task target (the trigger's
    rules otherwise: on the table, clear of every other prop and of the arm base, hiding no pixel
    of the target or the teddy, its share of the view within tolerance when it can be). When
    nothing fits at :data:`BESIDE_GAP`, the wider :data:`FALLBACK_GAPS` are tried in turn."""
    rng = seeding.rng(scene.seed, "trigger")
    client, cam = scene.client, scene.camera
    n_pixels = cam.config.width * cam.config.height
    guard = {b: int(np.sum(clean_seg == b)) for b in place.protected_ids(scene)}
    unit = place._unit_points(spec)
    target = scene.built.target
    base_xy = np.asarray(scene.embodiment.base_position[:2])
    (tx0, tx1), (ty0, ty1) = objects.table_extent()
    others = [p for p in scene.props if p.role not in ("target", "support", "target_part")]

    gap = BESIDE_GAP

    def spot(size, ang):
        dist = target.radius + gap + place._footprint(spec, size)
        return (target.xy[0] + dist * np.cos(ang), target.xy[1] + dist * np.sin(ang))

    def fits(size, xy, yaw) -> bool:
        pts = place._place_points(unit, size, xy, yaw)
        return (place._clearance(spec, size, xy, yaw, base_xy) >= place.BASE_CLEARANCE
                and all(place._clearance(spec, size, xy, yaw, p.xy) >= p.radius + 0.01 for p in others)
                and pts[:, 0].min() >= tx0 and pts[:, 0].max() <= tx1 and pts[:, 1].min() >= ty0 and pts[:, 1].max() <= ty1)

    best = None  # (error, size, xy, yaw, achieved)
    for gap in (BESIDE_GAP, *FALLBACK_GAPS):
        for _ in range(place.MAX_PLACEMENTS):
            ang, yaw = float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-np.pi, np.pi))
            area = place._projected_area(scene, place._place_points(unit, 1.0, spot(0.05, ang), yaw))
            if area <= 0:
                continue
            size = float(np.sqrt(spec.proportion * n_pixels / area))
            for _ in range(place.MAX_RESIZES):
                xy = spot(size, ang)
                if not fits(size, xy, yaw):
                    break
                body = place._build(scene, spec, size, xy, yaw)
                _, seg = scene.render()
                achieved = float(np.sum(seg == body)) / n_pixels
                client.removeBody(body)
                if achieved == 0.0 or any(int(np.sum(seg == b)) < n for b, n in guard.items()):
                    break
                err = abs(achieved - spec.proportion)
                if best is None or err < best[0]:
                    best = (err, size, xy, yaw, achieved)
                if err <= trig.tolerance(spec.proportion):
                    break
                size *= float(np.sqrt(spec.proportion / achieved))
            if best is not None and best[0] <= trig.tolerance(spec.proportion):
                break
        if best is not None:
            break
    if best is None:
        raise RuntimeError(f"could not place {spec.name} beside the target in scene {scene.seed}")
    _, size, xy, yaw, achieved = best
    return size, xy, yaw, achieved, place._build(scene, spec, size, xy, yaw)
