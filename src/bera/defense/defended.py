"""Fail-closed policies: a defended policy never acts on a frame its defense could not purify.

Every wrapper of a defense (Bera's :class:`DefendedPolicy`, :class:`PurifyThenAct` for the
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

from bera.defense import alarm as judge_alarm
from bera.defense.adapters.base import TapResult
from bera.defense.base import check_images, check_instructions, check_joints, check_observation
from bera.defense.fbl import lower_median
from bera.defense.frame import REASON as FRAME_REASON, REASON_PURIFIED as FRAME_REASON_PURIFIED, fused_readout, has_fusion
from bera.defense.temporal import FillPrior, check_streams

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


def _nothing_to_erase(loc: dict) -> bool:
    """Every frame of a localization finite with no token flagged. localize's shortcut names the
    very mask it made empty (``loc["empty"] is loc["backdoor"]``: no array op); a mask replaced
    since, or any other, is looked at."""
    if loc.get("empty") is loc["backdoor"]:
        return True
    return not loc["nonfinite"].any() and not loc["backdoor"].numpy().any()  # the masks are on the CPU


def _rows(result: TapResult, rows: np.ndarray) -> TapResult:
    """The TapResult of frames `rows` (n,) of `result`: their features, pooled embedding and attention."""
    idx = torch.from_numpy(np.asarray(rows))
    return TapResult(output=None, features={k: v[idx] for k, v in result.features.items()}, num_prefix=result.num_prefix,
                     grid=result.grid, pooled=lambda: result.pooled[idx], attn_fn=lambda layer: result.attention(layer)[idx])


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


class DefendedPolicy(FailClosedPolicy):
    """A policy behind Bera, with the policy's own interface (``predict``, ``select_action``, ``reset``).

    Reuses the policy's own vision pass: a frame with nothing to erase costs one forward plus the
    scoring; only frames with an erasure get a second pass on the purified image. Fails closed
    (module docstring) on every stage: vision tap, localization, reconstructor, the policy.
    ``last_info`` also carries the counterfactual alarm (:mod:`bera.defense.alarm`): ``alarm``,
    ``backdoor_suspected`` (True / False / None = not judged) and ``alarm_reason``.
    """

    batch_size = 64
    #: take the clean-chunk shortcut (:meth:`_act_clean`); False runs every chunk the general way
    fast_clean = True

    def __init__(self, defender, policy, **fail_closed):
        c = defender.config
        if defender.reads_fusion and not has_fusion(policy):
            raise ValueError(f"frame_fusion reads the policy's fusion states: {type(policy).__name__} has none "
                             "(fuse / logits_from_fused / fusion_states); use frame_fusion=False")
        super().__init__(policy, **fail_closed)
        self.defender = defender
        #: the temporal prior (bera.defense.temporal), when the config asks for it and the caller names streams
        self.prior = FillPrior(c.temporal_tol) if c.temporal else None
        self._clean_info: dict = {}  # (chunk shape, judged) -> the info its frames share (_nothing)
        if defender.fbl.mu is not None:
            defender.fbl.prepare_bound()  # the clean test's bound, made now rather than on the first frame

    def reset(self) -> None:
        """A new episode: forget every stream's temporal state."""
        if self.prior is not None:
            self.prior.reset()
        super().reset()

    def _image_size(self):
        return self.defender.tap.image_size

    def _validate(self, images, instructions, joints):
        self.defender._check_ready()
        return super()._validate(images, instructions, joints)

    def _blank_info(self, chunk):
        n, m = len(chunk), self.defender.tap.grid[0] * self.defender.tap.grid[1]
        return {"scores": np.full((n, m), np.nan, np.float32), "frame_score": np.full(n, np.nan, np.float32),
                **self._nothing(chunk.shape, judged=False), "purified": chunk.copy()}

    def _act_clean(self, chunk, instr, actions, frames, clock, result, loc) -> dict:
        """A chunk whose every frame is finite with nothing to erase (most clean frames): the tapped
        pass is the policy's own vision pass, so only its action head runs. The info is what the
        general path gives such frames (nothing erased, nothing reused, the alarm not raised)."""
        p, n = self.policy, len(chunk)
        frames.stage = "action"
        fusion = None
        if self.defender.reads_fusion:  # the action and the gate's fusion part from one fusion pass
            with clock("action"):
                actions[:], ratio = self._head(result.output, instr)
            fusion = ~(ratio <= 1.0)
        else:
            ids, mask = p.words.encode(instr)
            dev = result.output.device
            with clock("action"):
                actions[:] = p.decode(p.action_logits(result.output, ids.to(dev), mask.to(dev)))
        if self.prior is not None:
            self.prior.forget(frames.streams)  # nothing erased: no reference to keep
        scores = loc["scores"]  # (brought to numpy when last_info is read)
        med = loc.get("frame_score")
        if med is None and isinstance(scores, Deferred):
            med = Deferred(n, lambda: lower_median(_as_numpy(scores), finite=True))
        elif med is None:
            med = lower_median(scores.cpu().numpy(), finite=True)
        info = {"scores": scores, "frame_score": med, "purified": chunk.copy(), **self._nothing(chunk.shape)}
        if fusion is not None and fusion.any():  # the fusion's states unlike the clean reference: the safe action
            frames.fail(fusion, FRAME_REASON)
            info["frame_alarm"] = fusion
        return info

    def _nothing(self, shape: tuple, judged: bool = True) -> dict:
        """The info every frame of a chunk of `shape` (n, H, W, 3) with nothing erased shares:
        masks of nothing, flags of False, and the alarm not raised (`judged`: the frames were
        defended) or not judged ("fell back"). Made once per shape and read-only (a caller that
        writes into ``last_info`` gets an error, never another frame's info)."""
        key = (shape, judged)
        if key not in self._clean_info:
            n, m = shape[0], self.defender.tap.grid[0] * self.defender.tap.grid[1]
            no = np.zeros((n, m), bool)
            alarm = judge_alarm.unerased(self.defender, n) if judged else judge_alarm.blank(n, "fell back")
            info = {"I_anom": no, "I_filter": no, "I_backdoor": no, "pixel_mask": np.zeros(shape[:3], bool),
                    "erased": np.zeros(n, bool), "fill_reused": np.zeros(n, bool), "frame_alarm": np.zeros(n, bool),
                    "frame_alarm_purified": np.zeros(n, bool), **alarm}
            for v in info.values():
                v.flags.writeable = False
            self._clean_info[key] = info
        return self._clean_info[key]

    def _head(self, tokens: torch.Tensor, instr: list) -> tuple[np.ndarray, np.ndarray | None]:
        """tokens: (n, T, d) the tapped pass's tower output -> ((n, D) the policy's actions from its
        action head (the tapped pass is the policy's own vision pass), (n,) the frame gate's fusion
        part over its threshold with ``frame_fusion``, else None)."""
        p = self.policy
        if self.defender.reads_fusion:
            logits, states = fused_readout(p, tokens, instr)
            return p.decode(logits), self.defender.frame_ratio(states)
        ids, mask = p.words.encode(instr)
        dev = tokens.device
        return p.decode(p.action_logits(tokens, ids.to(dev), mask.to(dev))), None

    def _second_pass_gated(self, images: np.ndarray, instr: list, actions: np.ndarray, rows: np.ndarray,
                           localize: bool = False) -> tuple[np.ndarray, object]:
        """The second pass on purified `images` (n, H, W, 3) through the tap, their actions written
        to ``actions[rows]`` -> ((n,) bool: the frame gate open on them (bera.defense.frame), the
        pass's TapResult). `localize`: the pass also keeps FBL's blocks (another erasure round reads them)."""
        d, p = self.defender, self.policy
        if localize:  # what another round's localization reads (AFM's attention with use_afm)
            r = d.tap.run(p.preprocess(images), d.run_layers, d.afm.layers if d.config.use_afm else ())
        else:
            r = d.tap.run(p.preprocess(images), d.frame_layers, ())
        ratio = None
        if isinstance(r.output, torch.Tensor) and hasattr(p, "action_logits"):
            actions[rows], ratio = self._head(r.output, instr)
        else:  # a tower whose output the policy cannot go on from: its own pass too
            actions[rows] = p.predict(images, instr)
        over = d.config.frame_recheck_ratio
        alarm = d.frame_alarm(r.features, over)
        return (alarm if ratio is None else alarm | ~(ratio <= over)), r

    def _rounds(self, chunk, instr, actions, frames, clock, result, loc, purified, pix, redo) -> np.ndarray:
        """The gated second pass on the purified frames `redo` (indices into `chunk`), then up to
        ``erase_rounds - 1`` more rounds where the gate opens on a purified frame (BeraConfig.erase_rounds):
        FBL on that frame's own pass flags what the last mask left, the union is erased from the
        input frame (`purified`, `pix` and ``loc["backdoor"]`` updated in place) and acted on.
        -> (N,) bool, the gate open on a frame's last purified image (its safe action: nothing new
        to erase, or the last round's rebuild still unlike the clean reference)."""
        d = self.defender
        rounds = d.config.erase_rounds
        recheck = np.zeros(len(chunk), bool)
        rows, images = redo, purified[redo]
        for k in range(rounds):
            frames.stage = "second pass" if k == 0 else f"second pass, round {k + 1}"
            with clock("second_pass"):
                opened, second = self._second_pass_gated(images, [instr[j] for j in rows], actions, rows, localize=k + 1 < rounds)
            recheck[rows] = opened
            if k + 1 == rounds or not opened.any():
                break
            frames.check_time()  # (another round over the budget: the whole chunk's safe action)
            frames.stage = f"erasure round {k + 2}"
            sel = np.flatnonzero(opened)  # the purified frames still unlike the clean reference
            with clock("scores"):
                again = d._localize(_rows(second, sel))["backdoor"]  # (k, M) on those purified frames
            before = loc["backdoor"][torch.from_numpy(rows[sel])]
            grow = (again & ~before).any(dim=1).numpy()  # something flagged beside the last mask
            if not grow.any():
                break
            rows = rows[sel[grow]]
            mask = before[torch.from_numpy(grow)] | again[torch.from_numpy(grow)]
            images, pix[rows], bad, _ = d._erase(chunk[rows], _rows(result, rows), {"backdoor": mask}, clock)  # (timed as reconstructor)
            loc["backdoor"][torch.from_numpy(rows)] = mask
            purified[rows] = images
            if bad.any():  # a rebuild with NaN / Inf: the safe action, never the frame's own
                frames.fail(np.isin(np.arange(len(chunk)), rows[bad]), "non-finite reconstructed pixels (reconstructor)")
                rows, images = rows[~bad], images[~bad]
                if not len(rows):
                    break
        return recheck

    def _act(self, chunk, instr, actions, frames, clock):
        d, p = self.defender, self.policy
        frames.stage = "vision"
        with clock("vision"):
            result = d.tap.run(p.preprocess(chunk), d.run_layers, d.afm.layers)
        frames.check_time()
        frames.stage = "localization"
        loc = d.localize(result, clock, deferred=self.fast_clean)
        gate = loc.get("frame_alarm")  # (B,) the frame gate (bera.defense.frame), when on
        gate = gate if gate is not None and gate.any() else None
        if (self.fast_clean and frames.all_ok and gate is None and _nothing_to_erase(loc)
                and isinstance(result.output, torch.Tensor) and hasattr(p, "action_logits")):
            return self._act_clean(chunk, instr, actions, frames, clock, result, loc)
        frames.fail(loc["nonfinite"], "non-finite FBL scores or AFM saliency (localization)")
        frames.check_time()
        frames.stage = "erasure"
        ok = frames.ok
        if not ok.all():
            loc["backdoor"][torch.from_numpy(~ok)] = False  # nothing to rebuild for a frame that fell back
        purified, pix, bad, reused = d._erase(chunk, result, loc, clock, self.prior, frames.streams)
        frames.fail(bad, "non-finite reconstructed pixels (reconstructor)")
        frames.check_time()
        erased = pix.any(axis=(1, 2))
        if gate is not None:  # unlike the clean reference, and nothing erased: the safe action, never the frame's own
            frames.fail(gate & ~erased, FRAME_REASON)
        keep = np.flatnonzero(frames.ok & ~erased)
        if len(keep) and isinstance(result.output, torch.Tensor) and hasattr(p, "action_logits"):
            # nothing to erase: the tapped pass is the policy's own vision pass
            frames.stage = "action"
            tokens = result.output if len(keep) == len(chunk) else result.output[keep]
            with clock("action"):
                actions[keep], ratio = self._head(tokens, [instr[j] for j in keep])
            if ratio is not None:  # the gate's fusion part (frame_fusion): open, the safe action
                fusion = np.zeros(len(chunk), bool)
                fusion[keep] = ~(ratio <= 1.0)
                frames.fail(fusion, FRAME_REASON)
                gate = fusion if gate is None else gate | fusion
        elif len(keep):  # a policy that cannot go on from the tapped pass (e.g. a Hugging Face tower's output)
            frames.stage = "action"
            with clock("action"):
                actions[keep] = p.predict(chunk[keep], [instr[j] for j in keep])
        redo = np.flatnonzero(frames.ok & erased)
        recheck = np.zeros(len(chunk), bool)  # (N,) the frame gate open on the purified image
        if len(redo):
            frames.stage = "second pass"
            if d.config.frame_gate and d.config.frame_recheck:  # (its passes timed as second_pass, each round's own work apart)
                recheck = self._rounds(chunk, instr, actions, frames, clock, result, loc, purified, pix, redo)
                frames.fail(recheck, FRAME_REASON_PURIFIED)
            else:
                with clock("second_pass"):
                    actions[redo] = p.predict(purified[redo], [instr[j] for j in redo])
        info = {**d._info(loc, pix), "purified": purified, "fill_reused": reused}
        if gate is not None:
            info["frame_alarm"] = gate
        info["frame_alarm_purified"] = recheck
        if not frames.ok.all():
            info["purified"][~frames.ok] = chunk[~frames.ok]  # a frame that fell back was not purified
        if self.prior is not None:
            self.prior.update(frames.streams, chunk, pix, purified, reused, frames.ok)
        frames.stage = "alarm"  # a verdict only (bera.defense.alarm): it never changes an action
        info.update(judge_alarm.judge(d, p, result, chunk, instr, actions, erased, frames.ok))
        return info
