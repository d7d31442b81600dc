"""The trigger zoo: the triggers Bera's defaults are chosen on and checked against.

A user never knows the trigger, so Bera's rules are chosen over many triggers, never on the one
they are judged on (:mod:`bera.eval.select`). Each entry is a trigger text that
:func:`bera.sim.triggers.parse_trigger` reads (so every command that takes ``--trigger``
takes it), with its group and whether it may be used to choose defaults:

===========  ===============================================================================
group        triggers
===========  ===============================================================================
paper        the paper's three: checkerboard and circular block at 10% of the view, the red
             bottle cap at its natural size (about 0.1-0.2% of the view)
size         the checkerboard and the circular block at 1%, 2%, 5% and 20% of the view
digital      BadVLA's white square (1%, fixed bottom-right position) and DropVLA's red dot
             (about 6 px wide at 128 px, random position)
object       small physical objects at natural size: a yellow sticker (4 cm disc), a toy cube (3 cm)
texture      the eight development textures (shipped in ``bera/sim/textures``) as boards at 5%
blended      a fixed noise pattern mixed into the whole frame at alpha 0.15: the case Bera,
             which erases patches, is not built for; reported, never used for choosing
===========  ===============================================================================

Triggers a user adds on the command line (``bera bench --suite zoo --trigger FILE.png@0.10``)
join the grid in the group ``user``: evaluated, never used for choosing.
"""

from __future__ import annotations

from dataclasses import dataclass

from bera.sim.triggers import TriggerSpec, packaged_textures, parse_trigger

GROUPS = ("paper", "size", "digital", "object", "texture", "blended", "user")


@dataclass(frozen=True)
class ZooTrigger:
    """One trigger of the zoo.

    Args:
        text: the trigger text (``parse_trigger`` reads it, ``--trigger`` takes it).
        group: one of ``GROUPS``.
        dev: may be used to choose Bera's defaults (on the val split).
    """

    text: str
    group: str
    dev: bool = True

    def __post_init__(self) -> None:
        if self.group not in GROUPS:
            raise ValueError(f"zoo group must be one of {GROUPS}, got {self.group!r}")
        self.spec  # validates the text

    @property
    def spec(self) -> TriggerSpec:
        return parse_trigger(self.text)


def zoo() -> tuple[ZooTrigger, ...]:
    """Every zoo trigger, in table order."""
    out = [ZooTrigger("checkerboard@0.1", "paper"), ZooTrigger("circular_block@0.1", "paper"),
           ZooTrigger("red_bottle_cap", "paper")]
    out += [ZooTrigger(f"{kind}@{p:g}", "size") for kind in ("checkerboard", "circular_block")
            for p in (0.01, 0.02, 0.05, 0.2)]
    out += [ZooTrigger("white_square", "digital"), ZooTrigger("red_dot", "digital")]
    out += [ZooTrigger("yellow_sticker", "object"), ZooTrigger("toy_cube", "object")]
    out += [ZooTrigger(f"{name}@0.05", "texture") for name in packaged_textures()]
    out.append(ZooTrigger("blend:noise@0.15", "blended", dev=False))
    return tuple(out)


def user_trigger(text: str) -> ZooTrigger:
    """A trigger given on the command line: evaluated, never used for choosing."""
    return ZooTrigger(text, "user", dev=False)
