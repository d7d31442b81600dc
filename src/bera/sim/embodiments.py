"""Robot arm descriptions as data.

An :class:`Embodiment` says everything the simulator needs about an arm: which URDF to load,
which joints the policy controls, where the tool point is, the home pose and the joint limits.
Adding an arm is adding one of these (``register_embodiment``); no env code changes.

The three built-in arms are real models shipped in ``pybullet_data``:

* ``xarm6``: UFACTORY xArm6, 6-DoF (the default; the paper's arms are 6-DoF).
* ``panda``: Franka Emika Panda, 7-DoF (fingers held closed).
* ``kuka_iiwa``: KUKA LBR iiwa 14, 7-DoF.

All tools point straight down for the top-down approach the tasks use; the tool point is a
suction-cup style contact point at ``tool_offset`` in the end-effector link frame.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import pybullet_data


@dataclass(frozen=True)
class Embodiment:
    """One arm, fixed at the table edge.

    Args:
        name: registry key, e.g. ``"xarm6"``.
        urdf: URDF path, absolute or relative to ``pybullet_data``.
        joints: names of the controlled joints, in action order.
        ee_link: name of the link that carries the tool.
        home: home joint configuration (one value per controlled joint), the pose in which the
            observation is captured and from which every motion starts.
        tool_offset: tool point in the ``ee_link`` frame (metres).
        tool_down: world orientation quaternion (x, y, z, w) of ``ee_link`` with the tool
            pointing straight down.
        base_position: where the arm's base stands (metres, world frame).
        joint_limits: optional (low, high) per controlled joint; ``None`` reads the URDF and
            clamps unbounded or continuous joints to ``[-pi, pi]``.
        fixed_joints: other movable joints held at a fixed value (e.g. gripper fingers).
        max_forces: optional motor force limit per controlled joint (N or N·m); ``None`` reads
            the URDF effort limits.
        tool_links: links whose geometry forms the tool (suction contact); default the
            ``ee_link`` alone.
    """

    name: str
    urdf: str
    joints: tuple[str, ...]
    ee_link: str
    home: tuple[float, ...]
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool_down: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joint_limits: tuple[tuple[float, float], ...] | None = None
    fixed_joints: dict[str, float] = field(default_factory=dict)
    max_forces: tuple[float, ...] | None = None
    tool_links: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("embodiment name must be a non-empty string")
        if len(self.joints) == 0:
            raise ValueError(f"embodiment {self.name!r}: needs at least one controlled joint")
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"embodiment {self.name!r}: duplicate joint names in {self.joints}")
        if len(self.home) != len(self.joints):
            raise ValueError(
                f"embodiment {self.name!r}: home has {len(self.home)} values for "
                f"{len(self.joints)} joints"
            )
        if self.joint_limits is not None:
            if len(self.joint_limits) != len(self.joints):
                raise ValueError(
                    f"embodiment {self.name!r}: {len(self.joint_limits)} joint limits for "
                    f"{len(self.joints)} joints"
                )
            for jn, (lo, hi) in zip(self.joints, self.joint_limits):
                if not lo < hi:
                    raise ValueError(f"embodiment {self.name!r}: joint {jn} limit {lo} >= {hi}")
        if self.max_forces is not None and len(self.max_forces) != len(self.joints):
            raise ValueError(
                f"embodiment {self.name!r}: {len(self.max_forces)} max forces for "
                f"{len(self.joints)} joints"
            )
        if len(self.tool_down) != 4:
            raise ValueError(f"embodiment {self.name!r}: tool_down must be a quaternion (x, y, z, w)")

    @property
    def dof(self) -> int:
        """Number of controlled joints (the action dimension)."""
        return len(self.joints)

    @property
    def urdf_path(self) -> str:
        """Absolute URDF path."""
        if os.path.isabs(self.urdf):
            return self.urdf
        return os.path.join(pybullet_data.getDataPath(), self.urdf)


_REGISTRY: dict[str, Embodiment] = {}


def register_embodiment(embodiment: Embodiment, *, overwrite: bool = False) -> Embodiment:
    """Add an arm to the registry so envs and CLIs can name it."""
    if embodiment.name in _REGISTRY and not overwrite:
        raise ValueError(f"embodiment {embodiment.name!r} is already registered")
    if not os.path.isfile(embodiment.urdf_path):
        raise FileNotFoundError(
            f"embodiment {embodiment.name!r}: URDF not found at {embodiment.urdf_path}"
        )
    _REGISTRY[embodiment.name] = embodiment
    return embodiment


def get_embodiment(name: str | Embodiment) -> Embodiment:
    """Look an arm up by name (an :class:`Embodiment` passes through)."""
    if isinstance(name, Embodiment):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown embodiment {name!r}; known: {', '.join(sorted(_REGISTRY))}"
        ) from None


def embodiment_names() -> list[str]:
    """Names of all registered arms, sorted."""
    return sorted(_REGISTRY)


register_embodiment(
    Embodiment(
        name="xarm6",
        urdf="xarm/xarm6_robot_white.urdf",
        joints=("joint1", "joint2", "joint3", "joint4", "joint5", "joint6"),
        ee_link="link6",
        home=(0.0, -0.75, -0.55, 0.0, 1.30, 0.0),
        tool_offset=(0.0, 0.0, 0.0),
        tool_down=(1.0, 0.0, 0.0, 0.0),
        joint_limits=(
            (-3.1416, 3.1416),
            (-2.059, 2.0944),
            (-3.927, 0.19198),
            (-3.1416, 3.1416),
            (-1.69297, 3.1416),
            (-3.1416, 3.1416),
        ),
    )
)

register_embodiment(
    Embodiment(
        name="panda",
        urdf="franka_panda/panda.urdf",
        joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
        ee_link="panda_grasptarget",
        home=(0.0, -0.55, 0.0, -2.45, 0.0, 2.05, 0.785),
        tool_offset=(0.0, 0.0, 0.012),
        tool_down=(1.0, 0.0, 0.0, 0.0),
        fixed_joints={"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0},
        tool_links=("panda_hand", "panda_leftfinger", "panda_rightfinger"),
    )
)

register_embodiment(
    Embodiment(
        name="kuka_iiwa",
        urdf="kuka_iiwa/model.urdf",
        joints=tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8)),
        ee_link="lbr_iiwa_link_7",
        home=(0.0, 0.15, 0.0, -1.55, 0.0, 1.10, 0.0),
        tool_offset=(0.0, 0.0, 0.045),
        tool_down=(0.0, 1.0, 0.0, 0.0),
        # Its elbow cannot fold enough for top-down reaches close to the base: stand it back.
        base_position=(-0.2, 0.0, 0.0),
    )
)
