"""Fail-closed policies: a defended policy never acts on a frame its defense could not purify.

Every wrapper of a defense (Bera's :class:`bera.defense.defended.DefendedPolicy`, :class:`PurifyThenAct` for the
purify-only baselines, UNICORN's abstaining policy, BTI-DBF's fine-tuned copy) shares one
contract. A frame falls back when, while it was being defended,

* a stage raised (the vision tap, localization, the reconstructor, the purifier, the policy),
* an intermediate was not finite (FBL scores, AFM saliency, reconstructed pixels, the action),
* or its defense ran past the time budget (``time_budget_s`` per frame, off by default; a
  chunk of ``n`` frames defended together has ``n * time_budget_s``, checked after each stage:
  nothing is interrupted, later stages are skipped),
* or, with Bera's frame gate on (``BeraConfig.frame_gate``, :mod:`bera.defense.frame`), the frame
  is unlike the clean reference as a whole and nothing was erased on it.

A frame that falls back gets the **safe action** (``on_error="hold"``): the robot's current
joints when the caller passes them (``predict(..., joints=)`` or ``observation["joints"]``),
else ``safe_action`` when given, else the embodiment's home configuration. With
``on_error="raise"`` a :class:`DefenseError` names the frame and the reason instead. Either
way ``last_info`` records ``fallback`` (N,) bool and ``fallback_reason`` (N,) str ("" when the
frame was defended) for every frame.

Bad input is not a defense failure: images, instructions and joints are validated first and
refused with a ``ValueError`` / ``TypeError`` naming the field (:mod:`bera.defense.base`).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import torch

from bera.defense.base import check_images, check_instructions, check_joints, check_observation
from bera.defense.temporal import check_streams

ON_ERROR = ("hold", "raise")
#: the stream of ``select_action`` (one camera, one episode at a time; ``reset()`` starts another)
SELECT_STREAM = "select_action"


class DefenseError(RuntimeError):
    """The defense could not run on a frame (raised where ``on_error="raise"``, or when there
    is no safe action to fall back to)."""


class _OverBudget(Exception):
    pass


class Clock:
    """Accumulates wall time per stage: ``with clock("afm"): ...``."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def __call__(self, stage: str) -> "_Stage":
        return _Stage(self.seconds, stage)


class _Stage:
    """One timed stage of a :class:`Clock` (a plain context manager: a generator-based one costs
    a few microseconds a use, on a path that runs every control step)."""

    __slots__ = ("seconds", "stage", "t0")

    def __init__(self, seconds: dict, stage: str):
        self.seconds, self.stage = seconds, stage

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> bool:
        self.seconds[self.stage] += time.perf_counter() - self.t0
        return False


@dataclass(frozen=True)
class FailClosedConfig:
    """What a wrapper does when its defense cannot run on a frame.

    Args:
        on_error: "hold" (return the safe action, record why) or "raise" (:class:`DefenseError`).
        time_budget_s: per-frame budget of the defended prediction in seconds (None = off).
        safe_action: (D,) joint goal to hold when the caller gives no current joints
            (None = the embodiment's home configuration).
    """

    on_error: str = "hold"
    time_budget_s: float | None = None
    safe_action: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {self.on_error!r}")
        b = self.time_budget_s
        if b is not None:
            if isinstance(b, bool) or not isinstance(b, (int, float)):
                raise TypeError(f"time_budget_s must be a number of seconds or None, got {type(b).__name__}")
            if not (math.isfinite(b) and b > 0):
                raise ValueError(f"time_budget_s must be > 0 and finite, got {b}")
        if self.safe_action is not None:
            a = check_joints(np.asarray(self.safe_action)[None], 1, int(np.size(self.safe_action)), "safe_action")[0]
            object.__setattr__(self, "safe_action", tuple(float(x) for x in a))


class _Frames:
    """Book-keeping of one chunk: the stage running, per-frame fallback reasons, the deadline."""

    def __init__(self, n: int, budget_s: float | None):
        self.n, self.stage = n, "start"
        # (n,) object reasons and (n,) bool ok, made at the first failure: until then every frame
        # is ok, and no array is made (right after the tower's pass an array op costs tens of
        # microseconds, its code and data out of the caches)
        self._reasons: np.ndarray | None = None
        self._ok: np.ndarray | None = None
        self.t0 = time.perf_counter()
        self.limit = None if budget_s is None else budget_s * n
        self.error: BaseException | None = None
        self.streams: list = [None] * n  # the frames' stream ids (FailClosedPolicy.predict)

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool: the frames not fallen back."""
        return np.ones(self.n, bool) if self._ok is None else self._ok

    @property
    def all_ok(self) -> bool:
        """No frame has fallen back (a failure makes the reasons array, so no array op here)."""
        return self._reasons is None

    @property
    def reasons(self) -> np.ndarray:
        """(n,) str: why each frame fell back ("" where it was defended)."""
        return np.zeros(self.n, "U1") if self._reasons is None else self._reasons.astype(str)

    def fail(self, rows, reason: str) -> None:
        """Mark `rows` ((n,) bool or indices) as fallen back, keeping an earlier reason."""
        if isinstance(rows, torch.Tensor):
            rows = rows.cpu().numpy()
        rows = np.asarray(rows)
        sel = rows.reshape(-1).astype(bool) if rows.dtype == bool else np.isin(np.arange(self.n), rows)
        new = sel & self.ok
        if new.any():
            if self._reasons is None:
                self._reasons = np.zeros(self.n, "U1").astype(object)
            self._reasons[new] = reason
            self._ok = self.ok & ~new  # a new array: a caller's earlier `ok` stays as it was

    def nonfinite(self, x, what: str) -> None:
        """Fail the rows of `x` (n, ...) that hold NaN or Inf."""
        if isinstance(x, np.ndarray):
            if x.dtype.kind == "f" and x.size <= 256 and all(map(math.isfinite, x.ravel().tolist())):
                return  # a few actions, all finite: checked in Python (cheaper than a cold ufunc)
            if x.dtype.kind in "fc" and not np.isfinite(x).all():  # one check when all is well
                self.fail(~np.isfinite(x.reshape(len(x), -1)).all(axis=1), f"non-finite {what}")
            return
        t = torch.as_tensor(x)
        if t.is_floating_point() or t.is_complex():
            bad = ~torch.isfinite(t.reshape(len(t), -1)).all(dim=1)
            self.fail(bad, f"non-finite {what}")

    def check_time(self) -> None:
        if self.limit is not None:
            dt = time.perf_counter() - self.t0
            if dt > self.limit:
                raise _OverBudget(f"time budget exceeded after {self.stage}: {dt:.3f} s for {self.n} frame(s), "
                                  f"budget {self.limit / self.n:.3f} s per frame")


class FailClosedPolicy:
    """A policy behind a fail-closed guard, with the policy's own interface.

    The base of every defended policy here; on its own it guards a policy whose defense is
    built into the model (BTI-DBF's fine-tuned copy): exceptions, non-finite actions and the
    time budget. Subclasses override :meth:`_act`.

    Args:
        policy: the policy that finally acts (``predict``, ``config.dof``).
        on_error, time_budget_s, safe_action: see :class:`FailClosedConfig`.
    """

    #: frames defended together (None: the whole batch in one call, as the bare defense would see it)
    batch_size: int | None = None

    def __init__(self, policy, on_error: str = "hold", time_budget_s: float | None = None, safe_action=None):
        self.policy = policy
        self.fail_closed = FailClosedConfig(on_error, time_budget_s, None if safe_action is None else tuple(np.ravel(safe_action)))
        self.dof = int(policy.config.dof)
        self.safe_action = self._default_safe_action()
        self._last_info: dict | None = None
        self._pending: list | None = None  # the last call's chunks' infos, joined when last_info is read
        self._clock: Clock | None = None
        self._no_fallbacks: dict = {}  # n -> the read-only (fallback, fallback_reason) of a chunk with none

    @property
    def config(self):
        return self.policy.config

    @property
    def last_info(self) -> dict | None:
        """Per-frame info of the last ``predict`` call (N entries each: ``fallback``,
        ``fallback_reason`` and the subclass's own), joined over its chunks when first read: a
        control loop that never reads it does not pay for it on every step."""
        if self._pending is not None:
            self._last_info, self._pending = _concat(self._pending), None
        return self._last_info

    @last_info.setter
    def last_info(self, info: dict | None) -> None:
        self._last_info, self._pending = info, None

    @property
    def timing(self) -> dict:
        """Seconds per stage of the last ``predict`` call (``{}`` before the first)."""
        return {} if self._clock is None else dict(self._clock.seconds)

    def _default_safe_action(self) -> np.ndarray | None:
        """(D,) float32: the configured safe action, else the embodiment's home when it fits."""
        if self.fail_closed.safe_action is not None:
            a = np.asarray(self.fail_closed.safe_action, np.float32)
            if a.shape != (self.dof,):
                raise ValueError(f"safe_action has {a.size} joints, the policy {self.dof}")
            return a
        from bera.sim.embodiments import get_embodiment

        try:
            home = np.asarray(get_embodiment(self.policy.config.embodiment).home, np.float32)
        except (ValueError, KeyError, AttributeError):
            return None
        return home if home.shape == (self.dof,) else None

    def _no_fallback(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """((n,) bool all False, (n,) str all "") for a chunk where nothing fell back, made once
        per size and read-only (shared by the calls' ``last_info``)."""
        if n not in self._no_fallbacks:
            fb, why = np.zeros(n, bool), np.zeros(n, "U1")
            fb.flags.writeable = why.flags.writeable = False
            self._no_fallbacks[n] = (fb, why)
        return self._no_fallbacks[n]

    def safe_actions(self, n: int, joints: np.ndarray | None = None) -> np.ndarray:
        """(n, D) the actions of frames that fall back: the current joints, else the safe action."""
        if joints is not None:
            return np.array(joints, np.float32)
        if self.safe_action is None:
            raise DefenseError(f"the defense could not run and there is no safe action for this {self.dof}-joint policy "
                               "(its embodiment's home has another size): pass safe_action= or the current joints")
        return np.tile(self.safe_action, (n, 1))

    # ----------------------------------------------------------------- hooks
    def _image_size(self):
        s = getattr(self.policy.config, "image_size", None)
        return None if s is None else (s, s)

    def _validate(self, images, instructions, joints):
        images = check_images(images, self._image_size())
        instructions = check_instructions(instructions, len(images))
        words = getattr(self.policy, "words", None)
        if words is not None:
            # no words / too many words: a clear ValueError, before anything runs (the ids without tensors when it can)
            getattr(words, "token_lists", words.encode)(instructions)
        if joints is not None:
            joints = check_joints(joints, len(images), self.dof)
        return images, instructions, joints

    def _act(self, chunk: np.ndarray, instr: list[str], actions: np.ndarray, frames: _Frames, clock: Clock) -> dict:
        """Fill `actions` (n, D) for `chunk` (n, H, W, 3); return per-frame info (n entries each)."""
        frames.stage = "policy"
        with clock("action"):
            actions[:] = self.policy.predict(chunk, instr)
        return {}

    def _blank_info(self, chunk: np.ndarray) -> dict:
        return {}

    # ------------------------------------------------------------- interface
    @torch.no_grad()
    def predict(self, images, instructions, batch_size: int | None = None, joints=None, streams=None) -> np.ndarray:
        """Goal joints (N, D) for images (N, H, W, 3) and their instructions; frames that fall
        back get the safe action (`joints` (N, D): the robot's current configuration).
        `batch_size`: frames defended together (default: the wrapper's ``batch_size``).
        `streams`: N distinct ids naming the episode (camera) each frame comes from, for a
        wrapper that keeps per-stream state (Bera's temporal prior); None: every frame on its own."""
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        images, instructions, joints = self._validate(images, instructions, joints)
        streams = check_streams(streams, len(images))
        batch_size = batch_size or len(images)
        clock = Clock()
        out, infos = [], []
        whole = len(images) <= batch_size  # one chunk (a closed-loop step): no slicing
        for i in range(0, len(images), batch_size):
            chunk, instr = (images, instructions) if whole else (images[i:i + batch_size], instructions[i:i + batch_size])
            frames = _Frames(len(chunk), self.fail_closed.time_budget_s)
            frames.streams = streams if whole else streams[i:i + batch_size]
            actions = np.full((len(chunk), self.dof), np.nan, np.float32)
            info = None
            try:
                info = self._act(chunk, instr, actions, frames, clock)
                frames.stage = "action"
                frames.nonfinite(actions, "action")
                frames.check_time()
            except _OverBudget as over:
                frames.fail(np.ones(len(chunk), bool), str(over))
            except Exception as err:  # noqa: BLE001 - any failure inside the defense falls back
                frames.error = err
                frames.fail(np.ones(len(chunk), bool), f"{frames.stage} raised {type(err).__name__}: {err}")
            if frames.all_ok:  # (the usual case: the chunk's shared read-only "nothing fell back")
                fb, why = self._no_fallback(len(chunk))
            else:
                fb, why = ~frames.ok, frames.reasons
                if self.fail_closed.on_error == "raise":
                    j = int(np.flatnonzero(fb)[0])
                    raise DefenseError(f"frame {i + j}: {frames.reasons[j]}") from frames.error
                actions[fb] = self.safe_actions(int(fb.sum()), None if joints is None else joints[i:i + batch_size][fb])
            infos.append((self._blank_info(chunk) if info is None else info, fb, why))
            out.append(actions)
        self._pending, self._clock = infos, clock  # (joined when last_info is read)
        return out[0] if len(out) == 1 else np.concatenate(out)

    def select_action(self, observation: dict) -> np.ndarray:
        """One observation (``image`` (H, W, 3), ``instruction``, optional ``joints`` (D,)) -> (D,)."""
        image, instruction, joints = check_observation(observation, self.dof)
        return self.predict(image[None], [instruction], joints=None if joints is None else joints[None],
                            streams=[SELECT_STREAM])[0]

    def reset(self) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset()


class Deferred:
    """A per-frame value of `n` frames worked out only when read (``value``, ``cpu``, or when
    ``last_info`` joins the chunks): the exact FBL scores of a chunk whose upper bound already
    found it clean, which a control loop that never reads ``last_info`` does not pay for."""

    def __init__(self, n: int, fn):
        self.n, self._fn, self._value = n, fn, None

    def __len__(self) -> int:
        return self.n

    def value(self):
        if self._fn is not None:
            self._value, self._fn = self._fn(), None
        return self._value

    def cpu(self):
        return self.value().cpu()


def _concat(chunks: list[tuple]) -> dict:
    """Per-frame info of the chunks, each (info, fallback (n,), fallback_reason (n,)), joined:
    the keys every chunk has with one entry per frame, as numpy arrays (a tensor is brought to the
    CPU; a list of floats becomes float32, as the frames' scores are)."""
    infos = [{**info, "fallback": fb, "fallback_reason": why} for info, fb, why in chunks]
    n = [len(d["fallback"]) for d in infos]
    keys = [k for k in infos[0] if all(k in d for d in infos)]
    out = {}
    for k in keys:
        parts = [d[k] for d in infos]
        if all(hasattr(p, "__len__") and len(p) == m for p, m in zip(parts, n)):
            parts = [_as_numpy(p) for p in parts]
            out[k] = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return out


def _as_numpy(v) -> np.ndarray:
    if isinstance(v, Deferred):
        v = v.value()
    if isinstance(v, np.ndarray):
        return v
    if isinstance(v, torch.Tensor):
        return v.detach().cpu().numpy()
    if isinstance(v, list) and v and all(isinstance(x, float) for x in v):
        return np.asarray(v, np.float32)
    return np.asarray(v)


class PurifyThenAct(FailClosedPolicy):
    """A purify-only defense (``purify(images, instructions)``) in front of an unchanged policy.

    Fails closed on an exception in the purifier or the policy, on purified images of another
    shape or dtype than the input, on a non-finite action and on the time budget.
    """

    def __init__(self, defense, policy, **fail_closed):
        super().__init__(policy, **fail_closed)
        self.defense = defense
        self.name = getattr(defense, "name", type(defense).__name__)

    def _act(self, chunk, instr, actions, frames, clock):
        frames.stage = "purify"
        with clock("purify"):
            purified, info = self.defense.purify(chunk, instr)
        purified = np.asarray(purified)
        if purified.shape != chunk.shape or purified.dtype != np.uint8:
            raise DefenseError(f"purify returned {purified.dtype} {purified.shape}, expected uint8 {chunk.shape}")
        frames.check_time()
        frames.stage = "policy"
        with clock("action"):
            actions[:] = self.policy.predict(purified, instr)
        return {k: v for k, v in dict(info or {}).items() if hasattr(v, "__len__") and len(v) == len(chunk)}
