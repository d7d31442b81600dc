"""Bera inside LeRobot: a registered processor step, and a fail-closed ``select_action`` wrapper.

Needs the ``lerobot`` extra and lerobot itself (``pip install --no-deps lerobot==0.4.4``: its
releases pin an older torch than ours; its processor module runs with ours, tested in
``tests/test_lerobot_step.py``).

* :class:`BeraPurifyStep` (registry name ``"bera_purify"``) is an ``ObservationProcessorStep``
  that purifies the camera images of an observation (``observation.images.*`` /
  ``observation.image``: (B, 3, H, W) or (3, H, W) float in [0, 1], or uint8) with a
  calibrated Bera defender. A step sees only the transition, so it holds the defender, and
  through it the policy's vision tower (FBL / AFM read its tokens). Images are handed to Bera as
  uint8 (x * 255 rounded); a frame Bera erased nothing on passes through untouched, an erased
  one comes back as ``purified / 255`` in the input's dtype and device, which is what LeRobot's
  ``preprocess_observation`` gives for the purified uint8 frame. The verdict goes into the
  transition's complementary data as ``bera_verdict`` (per image key: ``erased`` (B,) bool,
  ``patches`` (B, N) bool) and into ``last_info``. A defense fault raises (the step never
  passes on frames it could not purify); :class:`DefendedSelectAction` turns that into the safe
  action.
* Saved with the pipeline by its registry name: ``get_config`` records the policy checkpoint,
  the defense and its folder (and the checkpoint's SHA-256, checked on load). A step built around
  a defender object instead takes it back through ``from_pretrained(..., overrides={"bera_purify":
  {"defender": d}})``.
* :class:`DefendedSelectAction` wraps a LeRobot policy's ``select_action(batch)``: the step
  purifies the batch, the policy acts, and every fault (the step raising, a non-finite action,
  the time budget) gives the safe action - the batch's ``observation.state`` when it is the
  robot's joints, else ``safe_action`` - through :class:`bera.defense.fail_closed.FailClosedPolicy`.
* :class:`AsLeRobotPolicy` puts a bera policy behind LeRobot's batch interface, and
  :func:`env_batch` turns a ``bera/Tabletop-v0`` observation into a LeRobot batch with LeRobot's
  own ``preprocess_observation``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry, TransitionKey

from bera.defense.fail_closed import FailClosedPolicy

REGISTRY_NAME = "bera_purify"
CAMERA = "observation.images.top"
STATE = "observation.state"


def to_uint8(x: torch.Tensor) -> tuple[np.ndarray, bool]:
    """(B, H, W, 3) uint8 from LeRobot images (B, 3, H, W) or (3, H, W), float in [0, 1] or
    uint8; and whether the input had no batch axis."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"camera images must be torch tensors, got {type(x).__name__}")
    single = x.ndim == 3
    x = x[None] if single else x
    if x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"camera images must be (B, 3, H, W) or (3, H, W), got {tuple(x.shape)}")
    if x.dtype == torch.uint8:
        u = x
    elif x.is_floating_point():
        if not torch.isfinite(x).all():
            raise ValueError("camera images contain NaN or Inf")
        u = (x.detach().float() * 255.0).round().clamp(0, 255).to(torch.uint8)
    else:
        raise ValueError(f"camera images must be float in [0, 1] or uint8, got {x.dtype}")
    return u.permute(0, 2, 3, 1).contiguous().cpu().numpy(), single


@ProcessorStepRegistry.register(name=REGISTRY_NAME)
@dataclass
class BeraPurifyStep(ObservationProcessorStep):
    """Purifies an observation's camera images with Bera (module docstring).

    Args:
        policy_path: the policy checkpoint whose vision tower Bera reads (with `defense_dir`).
        defense: a Bera variant from the registry ("bera", "bera-no-afm", ...).
        defense_dir: the defense folder (reconstructor, calibration).
        image_keys: observation keys to purify (None: every ``observation.image*`` key present).
        device: where the policy and defender run.
        policy_sha256: the checkpoint's SHA-256 (recorded on save; a mismatch on load is refused).
        defender: a calibrated ``BeraDefender`` to use instead of loading one (not saved).
    """

    policy_path: str | None = None
    defense: str = "bera"
    defense_dir: str | None = None
    image_keys: list[str] | None = None
    device: str = "cpu"
    policy_sha256: str | None = None
    defender: Any = field(default=None, repr=False)
    last_info: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.image_keys is not None:
            if isinstance(self.image_keys, str) or not all(isinstance(k, str) for k in self.image_keys):
                raise ValueError(f"image_keys must be a list of observation keys, got {self.image_keys!r}")
            self.image_keys = list(self.image_keys)
        if self.defender is None:
            if not (self.policy_path and self.defense_dir):
                raise ValueError(f"{REGISTRY_NAME} needs policy_path and defense_dir, or a defender: a pipeline saved "
                                 f"around a defender object loads with overrides={{'{REGISTRY_NAME}': {{'defender': d}}}}")
            self.defender = self._load()
        if not hasattr(self.defender, "purify") or not hasattr(self.defender, "tap"):
            raise ValueError(f"defender must be a calibrated BeraDefender, got {type(self.defender).__name__}")

    def _load(self):
        from bera.defense.registry import BERA_VARIANTS, build_defense
        from bera.policies.checkpoint import load_policy

        if self.defense not in BERA_VARIANTS:
            raise ValueError(f"defense must be a Bera variant {BERA_VARIANTS}, got {self.defense!r}")
        if not os.path.isdir(self.policy_path):
            raise FileNotFoundError(f"policy checkpoint folder not found: {self.policy_path}")
        policy, meta = load_policy(self.policy_path, self.device)
        if self.policy_sha256 is not None and meta.get("sha256") != self.policy_sha256:
            raise ValueError(f"{self.policy_path} is not the checkpoint this pipeline was saved with "
                             f"(sha256 {str(meta.get('sha256'))[:12]} != {self.policy_sha256[:12]})")
        self.policy_sha256 = meta.get("sha256")
        return build_defense(self.defense, policy, self.defense_dir, self.device)

    # ------------------------------------------------------------- the step
    def _keys(self, observation: dict) -> list[str]:
        if self.image_keys is not None:
            missing = [k for k in self.image_keys if k not in observation]
            if missing:
                raise KeyError(f"{REGISTRY_NAME}: observation lacks {missing}; it has {sorted(observation)}")
            return self.image_keys
        keys = [k for k in observation if k == "observation.image" or k.startswith("observation.images.")]
        if not keys:
            raise KeyError(f"{REGISTRY_NAME}: no camera image in the observation (keys {sorted(observation)})")
        return keys

    def _instructions(self, n: int) -> list[str] | None:
        comp = (self._current_transition or {}).get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = comp.get("task")
        if isinstance(task, str):
            task = [task] * n
        return list(task) if task is not None and len(task) == n else None

    def purify_images(self, x: torch.Tensor, instructions=None) -> tuple[torch.Tensor, dict]:
        """Purified images like `x` ((B, 3, H, W) or (3, H, W)) and Bera's per-frame info."""
        u8, single = to_uint8(x)  # (B, H, W, 3)
        purified, info = self.defender.purify(u8, instructions)
        out = x.clone() if not single else x[None].clone()
        erased = np.asarray(info["erased"], bool)
        if erased.any():
            rows = torch.from_numpy(np.flatnonzero(erased))
            p = torch.from_numpy(purified[erased]).permute(0, 3, 1, 2).to(out.device)  # (k, 3, H, W) uint8
            out[rows.to(out.device)] = p if out.dtype == torch.uint8 else p.to(out.dtype) / 255
        return (out[0] if single else out), info

    def observation(self, observation: dict) -> dict:
        keys = self._keys(observation)
        n = observation[keys[0]].shape[0] if observation[keys[0]].ndim == 4 else 1
        instructions = self._instructions(n)
        self.last_info = {}
        for key in keys:
            observation[key], self.last_info[key] = self.purify_images(observation[key], instructions)
        return observation

    def __call__(self, transition):
        out = super().__call__(transition)
        comp = dict(out.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        comp["bera_verdict"] = {k: {"erased": torch.from_numpy(np.asarray(v["erased"], bool)),
                                    "patches": torch.from_numpy(np.asarray(v["I_backdoor"], bool))}
                                for k, v in self.last_info.items()}
        out[TransitionKey.COMPLEMENTARY_DATA] = comp
        return out

    def get_config(self) -> dict[str, Any]:
        return {"policy_path": self.policy_path, "defense": self.defense, "defense_dir": self.defense_dir,
                "image_keys": self.image_keys, "device": self.device, "policy_sha256": self.policy_sha256}

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features  # same keys, shapes and dtypes


class _Shim:
    """What :class:`FailClosedPolicy` reads of the policy it guards: ``config.dof`` / ``embodiment``."""

    def __init__(self, policy, dof: int, embodiment: str | None):
        self.config = type("Config", (), {"dof": int(dof), "embodiment": embodiment or "", "image_size": None})()
        self._policy = policy

    def reset(self) -> None:
        if hasattr(self._policy, "reset"):
            self._policy.reset()


class DefendedSelectAction(FailClosedPolicy):
    """A LeRobot policy's ``select_action`` behind a :class:`BeraPurifyStep`, failing closed.

    Args:
        policy: a LeRobot policy (``select_action(batch) -> (B, D) tensor``).
        step: the :class:`BeraPurifyStep` (the one in the policy's preprocessor, or a new one).
        dof: action size (default: ``policy.config.output_features["action"].shape[0]``).
        embodiment: a bera arm name, whose home is the safe action when nothing else is given.
        on_error, time_budget_s, safe_action: see :class:`bera.defense.fail_closed.FailClosedConfig`.
    """

    def __init__(self, policy, step: BeraPurifyStep, dof: int | None = None, embodiment: str | None = None, **fail_closed):
        if dof is None:
            try:
                dof = int(policy.config.output_features["action"].shape[0])
            except (AttributeError, KeyError, TypeError, IndexError):
                raise ValueError("pass dof= (the policy's action size): its config has no output_features['action']") from None
        super().__init__(_Shim(policy, dof, embodiment), **fail_closed)
        self.lerobot_policy, self.step = policy, step
        self._batch: dict | None = None

    def _image_size(self):
        return self.step.defender.tap.image_size

    def select_action(self, batch: dict) -> torch.Tensor:
        """(B, D) action tensor for a LeRobot batch; a frame whose defense failed gets the safe
        action (``observation.state`` when it has ``dof`` columns); ``last_info`` says which."""
        if not isinstance(batch, dict):
            raise TypeError(f"batch must be a dict of LeRobot features, got {type(batch).__name__}")
        key = self.step._keys(batch)[0]
        images, _ = to_uint8(batch[key])  # (B, H, W, 3)
        task = batch.get("task")
        instr = [task] * len(images) if isinstance(task, str) else list(task) if task is not None else [""] * len(images)
        state = batch.get(STATE)
        joints = None
        if isinstance(state, torch.Tensor) and state.ndim == 2 and state.shape == (len(images), self.dof):
            joints = state.detach().cpu().numpy()
        self._batch = batch
        try:
            actions = self.predict(images, instr, joints=joints)  # (B, D)
        finally:
            self._batch = None
        device = state.device if isinstance(state, torch.Tensor) else "cpu"
        return torch.as_tensor(actions, dtype=torch.float32, device=device)

    def _act(self, chunk, instr, actions, frames, clock):
        frames.stage = "purify"
        batch = dict(self._batch)
        with clock("purify"):
            keys = self.step._keys(batch)
            infos = {}
            for k in keys:
                batch[k], infos[k] = self.step.purify_images(batch[k], instr)
        frames.check_time()
        frames.stage = "policy"
        with clock("action"):
            out = self.lerobot_policy.select_action(batch)
        actions[:] = torch.as_tensor(out).detach().float().cpu().numpy().reshape(actions.shape)
        first = infos[keys[0]]
        return {"erased": np.any([np.asarray(infos[k]["erased"], bool) for k in keys], axis=0),
                "I_backdoor": first["I_backdoor"], "frame_score": first["frame_score"]}


class AsLeRobotPolicy:
    """A bera policy (``predict(images, instructions)``) behind LeRobot's ``select_action(batch)``.

    Args:
        policy: e.g. :class:`bera.policies.vla.VLAPolicy`.
        image_key: the batch's camera key.
    """

    def __init__(self, policy, image_key: str = CAMERA):
        self.policy, self.image_key = policy, image_key
        out = type("Feature", (), {"shape": (int(policy.config.dof),)})()
        self.config = type("Config", (), {"output_features": {"action": out}, "embodiment": policy.config.embodiment})()

    @torch.no_grad()
    def select_action(self, batch: dict) -> torch.Tensor:
        images, _ = to_uint8(batch[self.image_key])  # (B, H, W, 3)
        task = batch["task"]
        task = [task] * len(images) if isinstance(task, str) else list(task)
        return torch.as_tensor(self.policy.predict(images, task), dtype=torch.float32)

    def reset(self) -> None:
        return None


def env_batch(observation: dict, joints=None, camera: str = "top") -> dict:
    """A LeRobot batch of one ``bera/Tabletop-v0`` observation, through LeRobot's own
    ``preprocess_observation`` (``observation.images.<camera>`` (1, 3, H, W) float in [0, 1],
    ``observation.state`` (1, D) from `joints`) plus ``task``: [instruction]."""
    from lerobot.envs.utils import preprocess_observation

    raw = {"pixels": {camera: np.asarray(observation["image"])[None]}}
    if joints is not None:
        raw["agent_pos"] = np.asarray(joints, np.float32)[None]
    return {**preprocess_observation(raw), "task": [observation["instruction"]]}
