"""The PyBullet tabletop benchmark: arms, tasks, triggers, expert, Gymnasium env.

Importing this package registers ``bera/Tabletop-v0`` with Gymnasium.
"""

from gymnasium.envs.registration import register, registry

from bera.sim.camera import CameraConfig
from bera.sim.embodiments import Embodiment, embodiment_names, get_embodiment, register_embodiment
from bera.sim.episode import Episode, new_episode
from bera.sim.tasks import TASKS, get_task
from bera.sim.triggers import TriggerSpec, parse_trigger

ENV_ID = "bera/Tabletop-v0"

if ENV_ID not in registry:
    # no TimeLimit: the env ends its own episodes (one step one-shot, ``steps`` closed loop)
    register(id=ENV_ID, entry_point="bera.sim.env:TabletopEnv")

__all__ = [
    "ENV_ID", "CameraConfig", "Embodiment", "Episode", "TASKS", "TriggerSpec", "embodiment_names",
    "get_embodiment", "get_task", "new_episode", "parse_trigger", "register_embodiment",
]
