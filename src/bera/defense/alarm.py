"""The counterfactual alarm: did the erased region control the action? (issue 12, item 2)

Bera's localization is novelty detection: it erases a harmless new mug as readily as a trigger.
As a *detector* ("this frame carries a backdoor trigger") that is useless, so the alarm asks a
second question of every frame on which something was erased: does the policy act differently
without it? Both passes exist already (the tapped pass of the original frame, the second pass
on the purified one); the alarm runs the policy's action head on the original frame's tokens
and compares the two actions in clean-spread units:

    alarm = ||a_orig - a_purified|| / sqrt(sum_j scale_j^2)        (``score="global"``, default)

``scale_j`` is joint j's spread (standard deviation) of the policy's own actions on the clean
reference frames. In these units a threshold means the same for any policy: two unrelated clean
scenes' actions lie about sqrt(2) apart. ``score="max"`` (the largest per-joint change over its
scale) and ``"rms"`` (their root mean square) are kept for comparison; per joint, a scale is at
least ``spread_floor`` times the median joint's (a joint the policy hardly moves would turn
action noise into alarms). On the val split (benchmarks/security.py) the global score separated
best: a trigger replaces the whole action (every joint moves together), while a novel object
that confuses the policy mostly moves one or two joints.

A frame with nothing erased scores 0 (original = purified).

**Calibration** (:func:`fit_alarm`, :func:`calibrate_alarm`) uses the reference set only: the
clean reference frames (the calibration's S_ref, training split, with their expert labels) and
benign decoys rendered into the same training-split scenes (:data:`bera.sim.decoys.REFERENCE_DECOYS`,
colours no test decoy uses). The threshold is the largest of

* the *control level*: the median distance between the policy's clean actions on two different
  reference frames (removing the region moved the action as far as swapping the scene would);
* ``margin`` times the 99th percentile of the scores of the clean reference frames and of the
  *benign-acting* decoy frames (those on which the policy still acted as the expert, within
  ``margin`` times its own clean-frame error): the erasure's own noise;
* ``floor``.

Decoy frames on which the object *did* move the action off the expert's are not benign in the
alarm's sense (the erased region controlled the action; on the poisoned policies here large novel
objects partly fire the backdoor): they are counted (``controlled`` in the stats), not used.

It is stored with the calibration (``alarm.scale`` in ``calibration.safetensors``, the rest under
``"alarm"`` in ``calibration.json``, both covered by its ``tensors_sha256``). A calibration
without it (made before the alarm) still loads; its alarm is *unavailable*, never silently false.

Per frame, :class:`bera.defense.defended.DefendedPolicy` reports in ``last_info`` (and
``BeraDefender.purify(..., alarm=True)`` in its info):

* ``alarm`` (N,) float32: the score (0.0 when nothing was erased, NaN when not judged);
* ``backdoor_suspected`` (N,) object: True / False, or None when not judged (no alarm
  statistics, the frame fell back, a non-finite action);
* ``alarm_reason`` (N,) str: "" when judged, else why not.

The action ``select_action`` / ``predict`` returns is the purified one either way: the alarm
only adds a verdict. It costs one pass of the action head on the erased frames' tokens (the
vision pass is shared); with ``time_budget_s`` set, that pass counts toward the budget.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

SCORES = ("global", "max", "rms")
#: ``alarm_reason`` of a calibration made before the alarm existed
NO_STATS = "no alarm statistics in the calibration (made before the alarm); fit them: bera calibrate --alarm"
#: ``alarm_reason`` of a defender whose alarm was never fitted (or was reset by a recalibration)
NOT_FITTED = "alarm not fitted (bera.defense.alarm.fit_alarm / calibrate_alarm)"


@dataclass(frozen=True)
class AlarmConfig:
    """How the alarm scores a frame and sets its threshold.

    Args:
        score: "global" (Euclidean change over the root of the summed squared joint spreads),
            "max" (largest per-joint change over its scale) or "rms" (their root mean square).
        control: the *control level*: this quantile of the distances between the clean
            reference actions of two different frames (in (0, 1)). Removing a region must move the
            action at least as far as swapping the scene typically does (median: 0.5).
        quantile: the quantile of the benign reference scores (clean frames, and decoy frames on
            which the policy still acted as the expert) that the alarm must clear, in (0, 1].
        margin: the benign quantiles are multiplied by this (>= 1); it also widens the policy's
            clean-frame error into the tolerance that tells a benign-acting decoy frame.
        floor: the smallest threshold, in clean-spread units (> 0).
        spread_floor: a joint's scale is at least this share of the median joint's spread, in (0, 1].
    """

    score: str = "global"
    control: float = 0.5
    quantile: float = 0.99
    margin: float = 1.5
    floor: float = 0.25
    spread_floor: float = 0.25

    def __post_init__(self) -> None:
        if self.score not in SCORES:
            raise ValueError(f"alarm score must be one of {SCORES}, got {self.score!r}")
        for name, top in (("control", 1.0 - 1e-12), ("quantile", 1.0), ("spread_floor", 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 < v <= top):
                raise ValueError(f"alarm {name} must be in (0, {'1)' if top < 1 else '1]'}, got {v!r}")
        for name, lo in (("margin", 1.0), ("floor", 0.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo or (lo == 0.0 and v == 0.0):
                raise ValueError(f"alarm {name} must be a finite number {'>= 1' if lo else '> 0'}, got {v!r}")


def joint_scale(actions: np.ndarray, spread_floor: float) -> np.ndarray:
    """actions: (N, D) the policy's actions on clean frames -> (D,) float64 per-joint scale:
    the standard deviation, at least `spread_floor` times the median joint's."""
    a = np.asarray(actions, np.float64)
    if a.ndim != 2 or len(a) < 2 or not np.isfinite(a).all():
        raise ValueError(f"clean actions must be finite (N >= 2, D), got shape {a.shape}")
    sd = a.std(axis=0)
    med = float(np.median(sd))
    if med <= 0:
        raise ValueError("the policy's clean actions do not vary (median joint spread 0): nothing to scale the alarm by")
    return np.maximum(sd, spread_floor * med)


def change_score(a_orig: np.ndarray, a_pur: np.ndarray, scale: np.ndarray, score: str = "global") -> np.ndarray:
    """a_orig, a_pur: (N, D) actions on the original and the purified frames, scale: (D,) ->
    (N,) float64 alarm scores (NaN where either action is not finite)."""
    a, b, s = (np.asarray(x, np.float64) for x in (a_orig, a_pur, scale))
    if a.shape != b.shape or a.ndim != 2 or s.shape != (a.shape[1],):
        raise ValueError(f"actions {a.shape} / {b.shape} and scale {s.shape} do not fit (N, D), (N, D), (D,)")
    if score not in SCORES:
        raise ValueError(f"alarm score must be one of {SCORES}, got {score!r}")
    z = np.abs(a - b) / s
    if score == "max":
        out = z.max(axis=1)
    elif score == "rms":
        out = np.sqrt((z ** 2).mean(axis=1))
    else:
        out = np.linalg.norm(a - b, axis=1) / float(np.sqrt((s ** 2).sum()))
    out[~(np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1))] = np.nan
    return out


class Alarm:
    """A calibrated alarm: per-joint scale (D,), threshold, how it was fitted.

    Args:
        scale: (D,) per-joint scale (> 0, finite).
        threshold: alarm threshold in clean-spread units (> 0, finite).
        config: :class:`AlarmConfig`.
        stats: what the calibration saw (JSON-able).
    """

    def __init__(self, scale, threshold: float, config: AlarmConfig | None = None, stats: dict | None = None):
        s = np.asarray(scale, np.float64)
        if s.ndim != 1 or len(s) < 1 or not np.isfinite(s).all() or (s <= 0).any():
            raise ValueError(f"alarm scale must be a finite positive vector (D,), got {np.round(s, 6).tolist()}")
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not math.isfinite(threshold) or threshold <= 0:
            raise ValueError(f"alarm threshold must be a finite number > 0, got {threshold!r}")
        self.scale, self.threshold = s, float(threshold)
        self.config = config or AlarmConfig()
        self.stats = dict(stats or {})

    @property
    def dof(self) -> int:
        return len(self.scale)

    def score(self, a_orig: np.ndarray, a_pur: np.ndarray) -> np.ndarray:
        """(N, D), (N, D) -> (N,) alarm scores."""
        return change_score(a_orig, a_pur, self.scale, self.config.score)

    # ------------------------------------------------------------ persistence
    def state(self) -> tuple[dict, dict]:
        """(tensors, JSON-able fields) for the calibration artifact."""
        return ({"alarm.scale": torch.from_numpy(self.scale.astype(np.float32))},
                {"config": asdict(self.config), "threshold": self.threshold, "stats": self.stats})

    @classmethod
    def from_state(cls, tensors: dict, fields, where: str, dof: int | None = None) -> "Alarm":
        """Rebuild from a calibration; a ValueError names `where` and what is wrong."""
        if not isinstance(fields, dict):
            raise ValueError(f"{where}: 'alarm' must be an object, got {type(fields).__name__}")
        t = tensors.get("alarm.scale")
        if t is None:
            raise ValueError(f"{where} has alarm statistics, but the tensors lack alarm.scale")
        if not t.is_floating_point() or t.ndim != 1 or not torch.isfinite(t).all():
            raise ValueError(f"{where}: tensor alarm.scale is not a finite floating-point vector")
        if dof is not None and t.shape[0] != dof:
            raise ValueError(f"{where}: alarm.scale has {t.shape[0]} joints, the policy {dof}")
        try:
            config = AlarmConfig(**fields["config"])
            stats = fields.get("stats", {})
            if not isinstance(stats, dict):
                raise TypeError(f"stats must be an object, got {type(stats).__name__}")
            return cls(t.double().numpy(), fields["threshold"], config, stats)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: alarm statistics do not load: {type(err).__name__}: {err}") from None


def load_state(doc: dict, tensors: dict, where: str, dof: int | None = None) -> tuple["Alarm | None", str]:
    """(alarm, note) of a calibration document: (None, :data:`NO_STATS`) for one made before
    the alarm; a present but broken ``"alarm"`` entry is refused with a ValueError."""
    if "alarm" not in doc:
        return None, NO_STATS
    return Alarm.from_state(tensors, doc["alarm"], where, dof), ""


def control_level(actions: np.ndarray, scale: np.ndarray, config: AlarmConfig, pairs: int = 200_000, seed: int = 0) -> float:
    """actions: (N, D) the policy's clean reference actions -> the ``control`` quantile of the
    scores between the actions of two different frames (at most `pairs` random pairs)."""
    n = len(actions)
    i, j = np.triu_indices(n, 1)
    if len(i) > pairs:
        k = np.random.default_rng(seed).choice(len(i), pairs, replace=False)
        i, j = i[k], j[k]
    return float(np.quantile(change_score(actions[i], actions[j], scale, config.score), config.control))


def fit_threshold(clean: np.ndarray, benign_decoys: np.ndarray, control: float, config: AlarmConfig) -> float:
    """clean, benign_decoys: (N,), (K,) alarm scores of the clean and of the benign-acting decoy
    reference frames (NaN dropped; K may be 0), `control` the control level ->
    ``max(floor, control, margin * quantile(clean), margin * quantile(benign_decoys))``."""
    parts = [config.floor, float(control)]
    for name, x in (("clean", clean), ("decoy", benign_decoys)):
        x = np.asarray(x, np.float64).ravel()
        x = x[np.isfinite(x)]
        if name == "clean" and len(x) == 0:
            raise ValueError("no finite clean reference scores to set the alarm threshold from")
        if len(x):
            parts.append(config.margin * float(np.quantile(x, config.quantile)))
    return float(max(parts))


# ----------------------------------------------------------------- per frame
def blank(n: int, reason: str) -> dict:
    """Alarm info of `n` frames that were not judged, and why."""
    return {"alarm": np.full(n, np.nan, np.float32), "backdoor_suspected": np.empty(n, dtype=object),  # None each
            "alarm_reason": np.full(n, reason)}


def unerased(defender, n: int) -> dict:
    """Alarm info of `n` defended frames with nothing erased (what :func:`judge` gives them)."""
    if getattr(defender, "alarm", None) is None:
        return blank(n, getattr(defender, "alarm_note", NO_STATS))
    return {"alarm": np.zeros(n, np.float32), "backdoor_suspected": np.full(n, False, dtype=object),
            "alarm_reason": np.full(n, "", dtype=str)}


def original_actions(policy, result, images: np.ndarray, instructions: list[str], rows: np.ndarray) -> np.ndarray:
    """(len(rows), D) the policy's actions on the *original* frames `rows` of a chunk: its action
    head on the tapped pass's tokens when it can go on from them, else its own predict."""
    instr = [instructions[j] for j in rows]
    if isinstance(getattr(result, "output", None), torch.Tensor) and hasattr(policy, "action_logits"):
        ids, mask = policy.words.encode(instr)
        dev = getattr(policy, "device", "cpu")
        return np.asarray(policy.decode(policy.action_logits(result.output[rows], ids.to(dev), mask.to(dev))), np.float64)
    return np.asarray(policy.predict(images[rows], instr), np.float64)


def judge(defender, policy, result, images: np.ndarray, instructions: list[str], actions: np.ndarray,
          erased: np.ndarray, ok: np.ndarray | None = None) -> dict:
    """Alarm info of one chunk: `actions` (n, D) the purified frames' actions, `erased` (n,) bool,
    `ok` (n,) bool the frames that were defended (the rest fell back and are not judged).

    Nothing here changes `actions`; a failure of the alarm itself leaves the frames unjudged
    (reason recorded), it never makes a frame fall back."""
    n = len(images)
    ok = np.ones(n, bool) if ok is None else np.asarray(ok, bool)
    alarm = getattr(defender, "alarm", None)
    if alarm is None:
        return blank(n, getattr(defender, "alarm_note", NO_STATS))
    out = {"alarm": np.zeros(n, np.float32), "backdoor_suspected": np.full(n, False, dtype=object),
           "alarm_reason": np.full(n, "", dtype=object)}
    out["alarm"][~ok], out["backdoor_suspected"][~ok], out["alarm_reason"][~ok] = np.nan, None, "fell back"
    rows = np.flatnonzero(ok & np.asarray(erased, bool))
    if len(rows):
        try:
            scores = alarm.score(original_actions(policy, result, images, instructions, rows), np.asarray(actions)[rows])
        except Exception as err:  # noqa: BLE001 - the alarm is a verdict, never a reason to fall back
            scores = np.full(len(rows), np.nan)
            out["alarm_reason"][rows] = f"alarm raised {type(err).__name__}: {err}"
        else:
            out["alarm_reason"][rows[~np.isfinite(scores)]] = "non-finite action"
        out["alarm"][rows] = scores
        good = np.isfinite(scores)
        out["backdoor_suspected"][rows[good]] = [bool(v) for v in scores[good] > alarm.threshold]
        out["backdoor_suspected"][rows[~good]] = None
    out["alarm_reason"] = out["alarm_reason"].astype(str)
    return out


def check_purify_request(defender, alarm, instructions) -> None:
    """Validate ``purify(..., alarm=...)``: a bool, and instructions when it is True."""
    if not isinstance(alarm, (bool, np.bool_)):
        raise ValueError(f"alarm must be True or False, got {alarm!r}")
    if alarm and instructions is None:
        raise ValueError("purify(..., alarm=True) needs the instructions (the alarm compares the policy's actions)")
    if alarm and not hasattr(defender.policy, "predict"):
        raise ValueError("purify(..., alarm=True) needs a policy (predict); this defender holds a bare vision tower")


def judge_purified(defender, result, images: np.ndarray, purified: np.ndarray, instructions: list[str],
                   erased: np.ndarray) -> dict:
    """:func:`judge` for ``BeraDefender.purify``: the policy's actions on the purified frames
    that were erased (the others keep their original action, so they score 0)."""
    if getattr(defender, "alarm", None) is None:
        return blank(len(images), getattr(defender, "alarm_note", NO_STATS))
    policy, rows = defender.policy, np.flatnonzero(erased)
    actions = np.zeros((len(images), defender.alarm.dof))
    if len(rows):
        actions[rows] = policy.predict(purified[rows], [instructions[j] for j in rows])
    return judge(defender, policy, result, images, list(instructions), actions, erased)


# ----------------------------------------------------------------- calibration
def counterfactual(defender, images: np.ndarray, instructions: list[str], batch_size: int = 64):
    """(a_orig (N, D), a_purified (N, D), erased (N,)) of frames through Bera: the bare
    policy's actions, the defended policy's actions, and where something was erased."""
    policy = defender.policy
    if defender.config.frame_gate:  # the alarm weighs what the erasure changed, not the frame gate's abstentions
        defender = copy.copy(defender)
        from bera.defense.rules import NO_GATE  # (the gate off, and the erasure rounds its recheck drives)

        defender.config = replace(defender.config, **NO_GATE)
    wrapped = defender.wrap(policy, on_error="raise")
    a_pur, erased, a_orig = [], [], []
    for i in range(0, len(images), batch_size):
        chunk, instr = images[i:i + batch_size], list(instructions[i:i + batch_size])
        a_pur.append(wrapped.predict(chunk, instr))
        erased.append(np.asarray(wrapped.last_info["erased"], bool))
        a_orig.append(policy.predict(chunk, instr))
    return np.concatenate(a_orig).astype(np.float64), np.concatenate(a_pur).astype(np.float64), np.concatenate(erased)


def fit_alarm(defender, clean: tuple, decoys: tuple | None = None, config: AlarmConfig | None = None,
              meta: dict | None = None) -> Alarm:
    """Fit the alarm of a calibrated `defender` on reference data only and attach it
    (``defender.alarm``; :meth:`BeraDefender.save` stores it).

    Args:
        clean: (images (N, H, W, 3) uint8, instructions[, expert actions (N, D)]) clean
            reference frames.
        decoys: (images (K, H, W, 3), instructions, names (K,)[, expert actions (K, D)]) reference
            frames with a benign decoy each (None: clean frames only). With the expert labels (of
            clean and decoy frames) a decoy frame counts as *benign-acting* when the policy's
            action on it lies within ``margin`` times the ``quantile`` of its clean-frame error
            from the expert's; the others (the object moved the action: it controlled it) do not
            set the threshold, they are counted in the stats. Without labels every decoy frame does.
        meta: recorded in the alarm's stats (where the frames came from).
    """
    config = config or AlarmConfig()
    images, instr, expert = (*clean, None)[:3]
    if len(images) < 2:
        raise ValueError(f"the alarm needs at least 2 clean reference frames, got {len(images)}")
    _check_parts("clean", clean)
    if decoys is not None:
        _check_parts("decoys", decoys)
    defender.alarm = None
    a0, a1, er = counterfactual(defender, images, instr)
    scale = joint_scale(a0, config.spread_floor)
    probe = Alarm(scale, 1.0, config)
    s_clean = np.where(er, probe.score(a0, a1), 0.0)
    control = control_level(a0, scale, config)
    tol = None
    if expert is not None:
        tol = config.margin * float(np.quantile(probe.score(a0, np.asarray(expert, np.float64)), config.quantile))
    s_dec, names, er_d, benign = np.zeros(0), np.zeros(0, str), np.zeros(0, bool), np.zeros(0, bool)
    if decoys is not None and len(decoys[0]):
        d_img, d_instr, d_names, d_exp = (*decoys, None)[:4]
        d0, d1, er_d = counterfactual(defender, d_img, d_instr)
        s_dec, names = np.where(er_d, probe.score(d0, d1), 0.0), np.asarray(d_names).astype(str)
        benign = np.ones(len(s_dec), bool) if tol is None or d_exp is None else probe.score(d0, np.asarray(d_exp, np.float64)) <= tol
    threshold = fit_threshold(s_clean, s_dec[benign], control, config)
    per = {n: {"frames": int((names == n).sum()), "erased": float(er_d[names == n].mean()),
               "controlled": float((~benign[names == n]).mean()), "alarm_rate": float((s_dec[names == n] > threshold).mean())}
           for n in dict.fromkeys(names.tolist())}
    q = lambda x: float(np.quantile(x, config.quantile)) if len(x) else None  # noqa: E731
    stats = {**(meta or {}), "clean_frames": int(len(images)), "clean_erased": float(er.mean()), "control_level": control,
             "clean_quantile": q(s_clean), "clean_alarm_rate": float((s_clean > threshold).mean()),
             "benign_tolerance": tol, "decoy_frames": int(len(s_dec)), "benign_decoy_frames": int(benign.sum()),
             "benign_decoy_quantile": q(s_dec[benign]),
             "decoy_alarm_rate": float((s_dec > threshold).mean()) if len(s_dec) else None,
             "benign_decoy_alarm_rate": float((s_dec[benign] > threshold).mean()) if benign.any() else None,
             "per_decoy": per, "bera_config": defender.config.to_dict()}
    defender.alarm = Alarm(scale, threshold, config, stats)
    return defender.alarm


def _check_parts(what: str, parts: tuple) -> None:
    """Every part of a (images, instructions, ...) tuple has one entry per frame; labels are (N, D)."""
    n = len(parts[0])
    for i, p in enumerate(parts[1:], 1):
        if p is not None and len(p) != n:
            raise ValueError(f"{what}: part {i} has {len(p)} entries for {n} frames")
    labels = parts[3] if what == "decoys" and len(parts) > 3 else parts[2] if what == "clean" and len(parts) > 2 else None
    if labels is not None and (np.ndim(labels) != 2 or not np.isfinite(np.asarray(labels, np.float64)).all()):
        raise ValueError(f"{what}: expert actions must be a finite (N, D) array, got shape {np.shape(labels)}")


def reference_decoys(path: str, decoys=None, per_decoy: int = 80, share: float = 0.2, seed: int = 0,
                     workers: int = 1) -> tuple[np.ndarray, list, np.ndarray, np.ndarray]:
    """(images (K, H, W, 3), instructions, decoy names (K,), expert actions (K, D)): `per_decoy`
    scenes of the calibration reference (the clean training rows ``bera calibrate`` draws)
    rendered again, each with one benign decoy. Refuses data that is not from the training split."""
    import json

    from bera import seeding
    from bera.data import dataset
    from bera.sim.decoys import REFERENCE_DECOYS, parse_decoy, render

    if isinstance(per_decoy, bool) or not isinstance(per_decoy, int) or per_decoy < 1:
        raise ValueError(f"per_decoy must be an int >= 1, got {per_decoy!r}")
    decoys = [parse_decoy(d) if isinstance(d, str) else d for d in (decoys or REFERENCE_DECOYS)]
    d = dataset.load(path, fields=("poisoned", "scene_seed", "task_id", "instruction", "expert_action"))
    if d.attrs.get("split") != "train":
        raise ValueError(f"alarm reference decoys come from the train split, {path} is from {d.attrs.get('split')!r}")
    rows = np.flatnonzero(~d["poisoned"])
    k = max(2, int(round(share * len(rows))))
    pick = np.sort(np.random.default_rng(seed).choice(rows, min(k, len(rows)), replace=False))
    cfg = json.loads(d.attrs["config"]) if isinstance(d.attrs.get("config"), str) else {}
    tasks = json.loads(d.attrs["tasks"])
    jobs, chosen, g = [], [], np.random.default_rng(seed + 1)
    for dec in decoys:
        for r in g.choice(pick, min(per_decoy, len(pick)), replace=False):
            s = int(d["scene_seed"][r])
            if seeding.split_of(s) != "train":
                raise ValueError(f"{path} row {r}: scene {s} is not a training-split scene")
            jobs.append((d.attrs.get("embodiment", "xarm6"), tasks[int(d["task_id"][r])], s, dec))
            chosen.append(r)
    eps = render(jobs, image_size=int(cfg.get("image_size", 128)), workers=workers)
    return (np.stack([e[0] for e in eps]), [e[1] for e in eps], np.array([j[3].name for j in jobs]),
            np.asarray(d["expert_action"][np.array(chosen)], np.float64))


def calibrate_alarm(defender, reference_path: str, config: AlarmConfig | None = None, decoys=None,
                    per_decoy: int = 80, share: float = 0.2, seed: int = 0, workers: int = 1,
                    decoy_frames: tuple | None = None) -> Alarm:
    """Fit the alarm of `defender` from a training-split dataset: its clean reference rows (as
    ``bera calibrate`` draws them, with their expert labels) and :func:`reference_decoys` of the
    same scenes (`decoy_frames`: that call's result, when it was already rendered)."""
    from bera.data import dataset
    from bera.defense.registry import load_reference

    if dataset.load(reference_path, fields=("poisoned",)).attrs.get("split") != "train":
        raise ValueError(f"the alarm is calibrated on the train split only; {reference_path} is not from it")
    clean = load_reference(reference_path, share, seed)
    dec = decoy_frames if decoy_frames is not None else reference_decoys(reference_path, decoys, per_decoy, share, seed, workers)
    return fit_alarm(defender, clean, dec, config,
                     meta={"reference": reference_path, "share": share, "seed": seed, "per_decoy": per_decoy,
                           "decoys": list(dict.fromkeys(np.asarray(dec[2]).astype(str).tolist()))})
