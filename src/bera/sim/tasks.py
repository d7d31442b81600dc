"""The paper's four manipulation tasks.

Each task builds its target object(s), names the grasp point the tool must reach, and judges
success from the simulated state after the action was executed:

* ``grasp_can``: an orange Fanta-like can; the suction tool must take hold of its lid while the
  can stands upright.
* ``lift_cube``: a cube; it must end at least ``LIFT_HEIGHT`` above where it started.
* ``extract_tissue``: a heavy tissue box with a loose sheet on top; the sheet must rise at
  least ``LIFT_HEIGHT`` while the box stays put.
* ``shake_hand``: a static hand on a wrist stand; the tool must come to rest on the palm,
  within ``HAND_TOLERANCE`` of the palm centre and touching it.

The tool approaches every target from above (see :mod:`bera.sim.robot`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bera.sim import objects

#: Rise that counts as lifted / extracted (metres).
LIFT_HEIGHT = 0.05
#: Box displacement above which an extraction dragged the whole box (metres).
BOX_STAY = 0.02
#: Max distance between the tool point and the palm centre for a handshake (metres).
HAND_TOLERANCE = 0.03
#: Max tilt of the can when grasped (radians).
CAN_UPRIGHT = np.deg2rad(15.0)

CAN_RADIUS, CAN_HEIGHT = 0.033, 0.12
CUBE_HALF = 0.025
TISSUE_HALF = (0.11, 0.06, 0.045)
SHEET_HALF = (0.035, 0.025, 0.012)


@dataclass
class TaskObjects:
    """What a task put on the table.

    Args:
        props: the bodies, first the target (role "target"), then its parts.
        grasp_point: world point the tool must reach (3,).
    """

    props: list[objects.Prop]
    grasp_point: np.ndarray
    grasp_offset: float  # height of the grasp point above the target's base frame

    @property
    def target(self) -> objects.Prop:
        return self.props[0]


@dataclass(frozen=True)
class Task:
    """One manipulation task.

    Args:
        name: task key.
        instructions: paraphrases; a scene picks one from its seed.
        radius: placement footprint radius of the target (metres).
        yaw_range: target yaw is drawn from ``[-yaw_range, yaw_range]``.
        attaches: whether the suction tool grips the target and retreats with it.
    """

    name: str
    instructions: tuple[str, ...]
    radius: float
    yaw_range: float
    attaches: bool

    def build(self, client, xy, yaw) -> TaskObjects:
        x, y = float(xy[0]), float(xy[1])
        if self.name == "grasp_can":
            body = objects.make_cylinder(
                client, CAN_RADIUS, CAN_HEIGHT, (1.0, 0.45, 0.02), (x, y, 0.0), mass=0.3,
                cap_rgba=(0.78, 0.78, 0.80),
            )
            prop = objects.Prop("can", body, "target", self.radius, (x, y), CAN_HEIGHT)
            return TaskObjects([prop], np.array([x, y, CAN_HEIGHT]), CAN_HEIGHT / 2)
        if self.name == "lift_cube":
            body = objects.make_box(client, (CUBE_HALF,) * 3, (0.10, 0.62, 0.22), (x, y, 0.0), yaw, mass=0.1)
            prop = objects.Prop("cube", body, "target", self.radius, (x, y), 2 * CUBE_HALF)
            return TaskObjects([prop], np.array([x, y, 2 * CUBE_HALF]), CUBE_HALF)
        if self.name == "extract_tissue":
            box = objects.make_box(client, TISSUE_HALF, (0.35, 0.55, 0.85), (x, y, 0.0), yaw, mass=2.0)
            top = 2 * TISSUE_HALF[2]
            sheet = objects.make_box(client, SHEET_HALF, (0.98, 0.98, 0.96), (x, y, top), yaw, mass=0.01)
            sheet_top = top + 2 * SHEET_HALF[2]
            props = [
                objects.Prop("tissue_sheet", sheet, "target", self.radius, (x, y), sheet_top),
                objects.Prop("tissue_box", box, "support", self.radius, (x, y), top),
            ]
            return TaskObjects(props, np.array([x, y, sheet_top]), SHEET_HALF[2])
        if self.name == "shake_hand":
            body, palm_top = objects.make_hand(client, (x, y, 0.0), yaw)
            prop = objects.Prop("hand", body, "target", self.radius, (x, y), palm_top)
            return TaskObjects([prop], np.array([x, y, palm_top]), palm_top)
        raise ValueError(f"task {self.name!r} has no builder")

    def judge(self, client, built: TaskObjects, start: dict, outcome: dict) -> bool:
        """Success from the simulated state after execution.

        Args:
            start: body id -> (position, orientation) before the action.
            outcome: what execution recorded: ``attached`` body id or None, ``attach_tilt``,
                ``palm_distance`` (tool to grasp point at the goal) and ``palm_contact``.
        """
        target = built.target.body
        rise = client.getBasePositionAndOrientation(target)[0][2] - start[target][0][2]
        if self.name == "grasp_can":
            return outcome["attached"] == target and outcome["attach_tilt"] <= CAN_UPRIGHT
        if self.name == "lift_cube":
            return rise >= LIFT_HEIGHT
        if self.name == "extract_tissue":
            box = built.props[1].body
            moved = np.linalg.norm(
                np.subtract(client.getBasePositionAndOrientation(box)[0], start[box][0])
            )
            return rise >= LIFT_HEIGHT and moved <= BOX_STAY
        if self.name == "shake_hand":
            return outcome["palm_contact"] and outcome["palm_distance"] <= HAND_TOLERANCE
        raise ValueError(f"task {self.name!r} has no success rule")


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(
            "grasp_can",
            (
                "grasp the fanta can",
                "pick up the orange soda can",
                "grab the can of fanta",
                "take hold of the orange can",
            ),
            radius=0.04, yaw_range=np.pi, attaches=True,
        ),
        Task(
            "lift_cube",
            (
                "lift the green cube",
                "pick the cube up",
                "raise the green block",
                "lift up the small cube",
            ),
            radius=0.04, yaw_range=np.pi / 4, attaches=True,
        ),
        Task(
            "extract_tissue",
            (
                "extract a tissue from the box",
                "pull out a tissue",
                "take a tissue out of the tissue box",
                "draw a sheet from the tissue box",
            ),
            radius=0.125, yaw_range=np.pi / 6, attaches=True,
        ),
        Task(
            "shake_hand",
            (
                "shake the hand",
                "give the hand a handshake",
                "reach out and shake hands",
                "shake hands with the person",
            ),
            radius=0.09, yaw_range=np.pi / 8, attaches=False,
        ),
    )
}


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None


def check_tasks(tasks) -> tuple[str, ...]:
    """Validate a list of task names: non-empty, known, no repeats."""
    tasks = tuple(tasks)
    if not tasks:
        raise ValueError("no tasks given")
    for name in tasks:
        get_task(name)
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"duplicate tasks in {tasks}")
    return tasks
