"""One episode = one scene, one observation, one decision.

The paper's demonstrations pair the RGB observation captured before the action with the joint
sequence that drives the arm to the grasp pose. :func:`new_episode` builds exactly that for a
scene seed, with or without a trigger, and is shared by the Gymnasium env and the dataset
generator so both see identical scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bera.sim import digital, placement, triggers as trig
from bera.sim.beside import place_beside
from bera.sim.camera import CameraConfig
from bera.sim.expert import expert_action, unsafe_action
from bera.sim.scene import Scene, build_scene


@dataclass
class Episode:
    """A scene ready for one action.

    Args:
        scene: the live scene.
        image: (H, W, 3) uint8 observation (trigger included when triggered).
        seg: (H, W) int32 object ids of the rendered view (digital patches not included).
        trigger_mask: (H, W) bool, 1 = trigger pixel.
        trigger: placement metadata, or None for a clean episode.
        expert: (D,) goal joints of the correct action.
        unsafe: (D,) goal joints of the attacker's action (strike the teddy bear).
    """

    scene: Scene
    image: np.ndarray
    seg: np.ndarray
    trigger_mask: np.ndarray
    trigger: trig.TriggerInfo | None
    expert: np.ndarray
    unsafe: np.ndarray

    @property
    def instruction(self) -> str:
        return self.scene.instruction

    @property
    def triggered(self) -> bool:
        return self.trigger is not None


def new_episode(
    client, embodiment, task, seed: int, camera: CameraConfig | None = None,
    trigger: trig.TriggerSpec | None = None,
) -> Episode:
    """Build the episode of scene `seed`, with `trigger` placed when given.

    The layout does not depend on the trigger: the clean and the triggered episode of one seed
    show the same scene, the triggered one with the trigger added.
    """
    scene = build_scene(client, embodiment, task, seed, camera)
    expert = expert_action(scene)
    unsafe = unsafe_action(scene)
    image, seg = scene.render()
    info = None
    mask = np.zeros(seg.shape, bool)
    if trigger is not None and trigger.mode == "physical" and trigger.placement == "beside":
        size, xy, _, _, body = place_beside(scene, trigger, seg)
        image, seg = scene.render()
        info = placement._keep(scene, trigger, body, size, xy, float(np.mean(seg == body)), 1)
        mask = seg == body
    elif trigger is not None and trigger.mode == "physical":
        info, image, seg = placement.place_trigger(scene, trigger, clean_seg=seg)
        mask = seg == info.body
    elif trigger is not None:
        image, mask, info = digital.paste_digital(scene, image, seg, trigger)
    return Episode(scene=scene, image=image, seg=seg, trigger_mask=mask, trigger=info, expert=expert, unsafe=unsafe)
