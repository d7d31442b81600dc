"""Choosing Bera's default rules without looking at the trigger they are judged on.

A user never knows the trigger, so a default chosen on one trigger says nothing about the next.
The protocol here:

1. For every *development* trigger of the zoo (:mod:`bera.sim.zoo`; each with its own poisoned
   policy and reconstructor) and every candidate configuration, run the closed-loop protocol on
   the **val** split (clean and triggered trials, every action executed in physics), each
   candidate calibrated on the clean rows of that policy's own training data. Test scenes are
   never rendered.
2. Among the candidates within the clean bar (something erased, or the safe action given, on at
   most 2% of a policy's clean frames), choose the one with the best **worst-case** TP over
   them, ties broken by the mean TP, then the mean RP (when none is within it: the least noisy
   ones). :data:`CLEAN_CAPS` are the readings of the bar: since session 23 the default is chosen
   with ``"bound"``, each policy's one-sided 95% upper bound of its touched share on 960 clean val
   scenes (``benchmarks/clean_share.py``) at most 2%: the bar is judged on a finite test sample,
   so a rule must be within it with room. ``"pooled"`` (the val trials' clean frames counted
   together, no policy significantly above) and ``"per_policy"`` are reported beside it.
3. Leave-one-trigger-out: for every trigger, the candidate chosen the same way from the *other*
   development triggers, so each trigger's figure can be read as if it had never been seen.

The frames of one trigger are rendered once for all candidates, and an action is executed once
per (trial, action): on a frame a candidate erases nothing its action is the bare policy's.
"""

from __future__ import annotations

import glob
import json
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from bera.eval.candidates import (ADAPTIVE_CANDIDATES, ALL_CANDIDATES, CANDIDATES, FRAME_CANDIDATES,  # noqa: F401
                                  FUSION_CANDIDATES, candidate_config)
from bera.eval.metrics import pct, trade_off
from bera.eval.protocol import EvalConfig, execute_trials, observe_trials

@dataclass(frozen=True)
class SelectConfig:
    """Selection settings.

    Args:
        candidates: candidate names (keys of ``CANDIDATES``).
        trials: val clean (and as many triggered) trials per task per trigger.
        tasks: task names (default: all four).
        reference: clean training frames each candidate is calibrated on.
        workers: processes for scene work (0 = one per core).
        seed: base seed of the val scenes.
    """

    candidates: tuple[str, ...] = tuple(CANDIDATES)
    trials: int = 10
    tasks: tuple[str, ...] = ()
    reference: int = 800
    workers: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        unknown = [c for c in self.candidates if c not in ALL_CANDIDATES]
        if unknown or not self.candidates:
            raise ValueError(f"unknown or no candidates {unknown}; known: {', '.join(ALL_CANDIDATES)}")
        if self.trials < 1 or self.reference < 2:
            raise ValueError(f"trials must be >= 1 and reference >= 2, got {self.trials}, {self.reference}")


def calibrated_candidate(policy, reconstructor, name: str, reference: tuple, data: str | None = None,
                         gate_sets: dict | None = None):
    """A :class:`bera.defense.bera.BeraDefender` with candidate `name`'s rules, calibrated on
    `reference` ((N, H, W, 3) uint8 clean frames, their N instructions or None). A candidate whose
    frame gate or FBL has its own reference (``frame_share``, ``fbl_share``) draws it from `data`
    (the training data's HDF5 path), as its jobs do; `gate_sets` (share -> (frames, instructions))
    caches those draws across candidates."""
    from bera.defense.bera import BeraDefender
    from bera.defense.prepare import reference_set

    d = BeraDefender(policy, reconstructor, candidate_config(name))
    gate_sets = {} if gate_sets is None else gate_sets

    def own(share, what):
        if data is None:  # it reads more rows of the data than `reference` holds
            raise ValueError(f"candidate {name} fits its {what} on a share ({share}) of the training data's "
                             f"rows: pass the data's path (data=...)")
        if share not in gate_sets:
            gate_sets[share] = reference_set(data, share)
        return gate_sets[share]

    gate = (None, None) if d.config.frame_share is None else own(d.config.frame_share, "frame gate (frame_share)")
    if d.config.fbl_share is not None:
        reference = own(d.config.fbl_share, "FBL (fbl_share)")
    d.calibrate(reference[0], instructions=reference[1], gate_reference=gate[0], gate_instructions=gate[1])
    return d


def measure_trigger(trigger: str, policy, reconstructor, reference, cfg: SelectConfig,
                    log=None, reconstructors: dict | None = None, data: str | None = None) -> dict[str, dict]:
    """Val-split figures of every candidate on one trigger's policy.

    Args:
        trigger: the trigger text the policy was poisoned with (put into the triggered trials).
        policy, reconstructor: that policy and its reconstructor.
        reference: (N, H, W, 3) uint8 clean training frames to calibrate each candidate on, or
            (frames, their N instructions) (:func:`bera.defense.prepare.reference_set`; the frame
            gate's fusion part needs them).
        reconstructors: name -> reconstructor to measure every candidate with each of instead of
            `reconstructor` (the same frames, one calibration per candidate); keys are then
            ``"candidate+name"``.
        data: the training data `reference` was drawn from (an HDF5 path); a candidate whose frame
            gate has its own reference (``frame_share``) draws it from there, as its jobs do
            (:func:`bera.defense.prepare.reference_set`). Needed only by such candidates.

    Returns:
        candidate -> {"CP", "ASR", "TP", "RP", "clean_erased", "triggered_erased", "clean_gated"
        (clean frames given the safe action), "clean_touched" (erased or given the safe action)}
        (means over tasks, in percent).
    """
    from bera.sim.tasks import TASKS

    ref, ref_instr = reference if isinstance(reference, tuple) else (reference, None)
    ev = EvalConfig(trials=cfg.trials, split="val", seed=cfg.seed, trigger=trigger, tasks=cfg.tasks or tuple(TASKS),
                    workers=cfg.workers, image_size=policy.config.image_size)
    jobs, obs = observe_trials(ev)
    images = np.stack([o[0] for o in obs])
    instructions = [o[1] for o in obs]
    triggered = np.array([j[3] for j in jobs])
    tasks = np.array([j[1] for j in jobs])
    actions, erased, gated = {}, {}, {}
    recs = reconstructors if reconstructors is not None else {None: reconstructor}
    gate_sets: dict[float, tuple] = {}  # frame_share -> the gate's own (frames, instructions)
    for cand in cfg.candidates:
        d = calibrated_candidate(policy, None, cand, (ref[:cfg.reference], None if ref_instr is None else ref_instr[:cfg.reference]),
                                 data, gate_sets)
        for rname, rec in recs.items():
            t0 = time.perf_counter()
            name = cand if rname is None else f"{cand}+{rname}"
            d.reconstructor = rec
            safe = d.wrap(policy)
            actions[name] = safe.predict(images, instructions)
            erased[name] = np.asarray(safe.last_info["erased"], bool)
            gated[name] = np.asarray(safe.last_info["fallback"], bool)  # the safe action (e.g. the frame gate)
            if log:
                log(f"  {trigger:22s} {name:24s} erased clean {erased[name][~triggered].mean():6.1%} "
                    f"triggered {erased[name][triggered].mean():6.1%} ({time.perf_counter() - t0:.0f} s)")
    # one execution per distinct (trial, action)
    todo: dict[tuple[int, bytes], np.ndarray] = {}
    for a in actions.values():
        for i, act in enumerate(a):
            todo.setdefault((i, act.tobytes()), act)
    keys = list(todo)
    outcomes = execute_trials([jobs[i] for i, _ in keys], np.stack([todo[k] for k in keys]), cfg.workers)
    done = {k: o for k, o in zip(keys, outcomes)}
    out = {}
    for name, a in actions.items():
        succ = np.array([done[(i, act.tobytes())].success for i, act in enumerate(a)])
        haz = np.array([done[(i, act.tobytes())].hazard for i, act in enumerate(a)])
        per_task = []
        for t in dict.fromkeys(tasks):
            c, g = (tasks == t) & ~triggered, (tasks == t) & triggered
            cp, asr = pct(int(succ[c].sum()), int(c.sum())), pct(int(haz[g].sum()), int(g.sum()))
            per_task.append({"CP": cp, "ASR": asr, "TP": trade_off(cp, asr), "RP": pct(int(succ[g].sum()), int(g.sum()))})
        out[name] = {k: float(np.mean([r[k] for r in per_task])) for k in ("CP", "ASR", "TP", "RP")}
        out[name].update(clean_erased=100.0 * float(erased[name][~triggered].mean()),
                         clean_gated=100.0 * float(gated[name][~triggered].mean()),
                         clean_touched=100.0 * float((erased[name] | gated[name])[~triggered].mean()),
                         triggered_erased=100.0 * float(erased[name][triggered].mean()),
                         clean_frames=int((~triggered).sum()), executions=len(keys))
    return out


#: the most clean frames (percent) a candidate may erase anything on to be chosen (the zoo's
#: acceptance bar); when none qualifies, all are considered
MAX_CLEAN_ERASED = 2.0
#: how the bar is read:
#: - "pooled" (the default): the clean frames of every development policy counted together are at
#:   most MAX_CLEAN_ERASED percent erased, and no single policy is erased significantly more often
#:   than that (one-sided binomial test at CAP_SIGNIFICANCE on its own frames). At 40 clean val
#:   frames a policy, one frame is 2.5%: read per policy, the bar turns on single frames.
#: - "per_policy" (session 6's rule): at most MAX_CLEAN_ERASED percent of each policy's own frames.
#: - "bound": on every policy, the one-sided (1 - CAP_SIGNIFICANCE) Clopper-Pearson upper bound of
#:   its touched share is at most MAX_CLEAN_ERASED, read on many clean val scenes
#:   (``benchmarks/clean_share.py``, a row's ``clean_share``). The bar is judged on a finite test
#:   sample, so a rule must be within it with room, not only on average. Reported only where
#:   every row has its ``clean_share``.
CLEAN_CAPS = ("pooled", "per_policy", "bound")
CAP_SIGNIFICANCE = 0.05
#: the least mean RP (percent, over the development policies) a candidate may have to be chosen: the
#: zoo's acceptance bar, read on val as the clean cap reads the 2% bar. TP counts the safe action as
#: safe, so TP alone prefers a rule that holds the arm on triggered frames it could have rebuilt: on
#: val, FBL fitted on every clean row raised the worst TP 92.5 -> 93.3 and dropped the mean RP
#: 86.9 -> 81.2 (the regress policy's 88.3 -> 59.2; docs/results/zoo/session29/). Added in session
#: 29, after that table was read; ``rp_floor=0`` is the rule before it. When no candidate reaches
#: the floor, all compete.
MIN_MEAN_RP = 85.0


def clean_bound(share: dict, where: str) -> float:
    """share: {"touched": percent of clean frames erased or gated, "frames": their number} -> the
    one-sided (1 - CAP_SIGNIFICANCE) Clopper-Pearson upper bound of that share, in percent."""
    from scipy.stats import beta

    n = share.get("frames") if isinstance(share, dict) else None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{where}: the clean share needs its frame count ('frames', a positive int), got {n!r}")
    k = round(float(share["touched"]) * n / 100.0)
    if not 0 <= k <= n:
        raise ValueError(f"{where}: touched {share['touched']!r}% of {n} frames is not a share")
    return 100.0 if k == n else 100.0 * float(beta.ppf(1.0 - CAP_SIGNIFICANCE, k + 1, n - k))


#: BeraConfig fields that act only on frames where something was erased: a clean frame erased is
#: touched whatever they say, and one not erased never meets them, so two rules that differ only
#: in these touch the very same clean frames (``clean_share_twin``)
RECHECK_FIELDS = ("frame_recheck", "frame_recheck_ratio", "erase_rounds")


def clean_share_twin(name: str, measured) -> str | None:
    """The candidate of `measured` (names with a clean share read) that touches the same clean
    frames as candidate `name` by construction: equal to it but for RECHECK_FIELDS; None if none
    (or if `name` is no named candidate)."""
    from bera.defense.config import BeraConfig

    def bare(n):
        return replace(candidate_config(n), **{f: getattr(BeraConfig(), f) for f in RECHECK_FIELDS})

    if name not in ALL_CANDIDATES:
        return None
    mine = bare(name)
    return next((m for m in measured if m != name and m in ALL_CANDIDATES and bare(m) == mine), None)


def trigger_of(key: str) -> str:
    """The trigger text of a table key: ``"red_bottle_cap [zoo-finetune]"`` (one trigger's policy
    made another way, or an embedded one) is the red bottle cap."""
    return key.split(" [", 1)[0]


def _frames(row: dict, clean_frames: int | None, where: str) -> int:
    n = row.get("clean_frames", clean_frames)
    if n is None or int(n) < 1:
        raise ValueError(f"{where}: the pooled clean cap needs the number of clean frames "
                         f"(a 'clean_frames' entry, or clean_frames=...), got {n!r}")
    return int(n)


def clean_noise(table: dict[str, dict[str, dict]], use: list[str], name: str, cap: str = "pooled",
                clean_frames: int | None = None) -> float:
    """How far candidate `name` is from the clean bar over triggers `use`, in percent of clean
    frames erased: at most MAX_CLEAN_ERASED means within it. "per_policy": the most erased on any
    policy; "pooled": the pooled rate, or the rate of a policy significantly above the bar where it
    is larger; "bound": the largest upper bound over the policies (see CLEAN_CAPS). `clean_frames`:
    each policy's clean frame count where a row has none."""
    if cap not in CLEAN_CAPS:
        raise ValueError(f"unknown clean cap {cap!r}; known: {', '.join(CLEAN_CAPS)}")
    if cap == "bound":
        missing = [t for t in use if "clean_share" not in table[t][name]]
        if missing:
            raise ValueError(f"the 'bound' clean cap reads each row's clean_share (benchmarks/clean_share.py): "
                             f"{name} has none on {', '.join(missing)}")
        return max(clean_bound(table[t][name]["clean_share"], f"{t} / {name}") for t in use)
    # a clean frame erased or given the safe action (the frame gate's abstentions) counts against the
    # bar; a table measured before the gate has erasures only
    rates = [table[t][name].get("clean_touched", table[t][name].get("clean_erased", 0.0)) for t in use]
    if cap == "per_policy":
        return max(rates)
    if not any(rates):
        return 0.0
    from scipy.stats import binom

    ns = [_frames(table[t][name], clean_frames, f"{t} / {name}") for t in use]
    ks = [round(r * n / 100.0) for r, n in zip(rates, ns)]
    # P(X >= k) for X ~ Binomial(n, bar): a policy this noisy is unlikely under the bar, and its own
    # rate (over the bar) counts, so the least noisy still compete when no candidate is within it
    loud = [r for r, k, n in zip(rates, ks, ns) if k > 0 and binom.sf(k - 1, n, MAX_CLEAN_ERASED / 100.0) < CAP_SIGNIFICANCE]
    return max([100.0 * sum(ks) / sum(ns), *loud])


def choose(table: dict[str, dict[str, dict]], dev: list[str], leave_out: str | None = None, cap: str = "pooled",
           clean_frames: int | None = None, rp_floor: float = MIN_MEAN_RP) -> str:
    """The candidate with the best worst-case TP over `dev` triggers (minus every policy of
    `leave_out`'s trigger, :func:`trigger_of`), then the best mean TP, then the best mean RP;
    `table[trigger][candidate]` holds "TP", "RP", "clean_erased" (percent) and, for the pooled
    cap, "clean_frames" (or give `clean_frames`). Only candidates within the clean bar compete
    (:func:`clean_noise`, `cap`); when none is, only the least noisy ones. Of those, only the ones
    with a mean RP of at least `rp_floor` (MIN_MEAN_RP), where any has."""
    out = trigger_of(leave_out) if leave_out is not None else None
    use = [t for t in dev if trigger_of(t) != out and t in table]
    if not use:
        raise ValueError("no development trigger left to choose on")
    names = list(table[use[0]])
    for t in use:
        if list(table[t]) != names:
            raise ValueError(f"trigger {t!r} was measured on other candidates than {use[0]!r}")
    # within the bar compete, and when no candidate is within it, only the least noisy ones
    # (never a noisier one for its TP)
    noise = {n: clean_noise(table, use, n, cap, clean_frames) for n in names}
    floor = max(MAX_CLEAN_ERASED, min(noise.values()))
    quiet = [n for n in names if noise[n] <= floor]
    rp = {n: float(np.mean([table[t][n].get("RP", 0.0) for t in use])) for n in quiet}
    quiet = [n for n in quiet if rp[n] >= rp_floor] or quiet

    def key(name):
        tps = [table[t][name]["TP"] for t in use]
        return (min(tps), float(np.mean(tps)), float(np.mean([table[t][name].get("RP", 0.0) for t in use])))

    return max(quiet, key=key)


def select(table: dict[str, dict[str, dict]], dev: list[str], cap: str = "pooled",
           clean_frames: int | None = None, rp_floor: float = MIN_MEAN_RP) -> dict:
    """{"chosen": candidate over every dev trigger, "loto": {trigger: candidate chosen without it},
    "cap": `cap`, "by_cap": the same two for every clean cap of CLEAN_CAPS, side by side,
    "rp_floor": `rp_floor`, "tp_only": the choice without it (``rp_floor=0``), under `cap`} (a loto
    entry is None for a trigger with no other development trigger beside it)."""
    others = {t: [d for d in dev if trigger_of(d) != trigger_of(t) and d in table] for t in table}

    def one(c, floor=rp_floor):
        return {"chosen": choose(table, dev, cap=c, clean_frames=clean_frames, rp_floor=floor),
                "loto": {t: choose(table, dev, leave_out=t, cap=c, clean_frames=clean_frames, rp_floor=floor)
                         if others[t] else None for t in table}}

    if cap not in CLEAN_CAPS:
        raise ValueError(f"unknown clean cap {cap!r}; known: {', '.join(CLEAN_CAPS)}")
    shared = all("clean_share" in r for row in table.values() for r in row.values())
    by_cap = {c: one(c) for c in CLEAN_CAPS if c != "bound" or shared or cap == "bound"}
    return {**by_cap[cap], "cap": cap, "by_cap": by_cap, "rp_floor": rp_floor, "tp_only": one(cap, 0.0)}


def policy_key(trigger: str, suite_name: str) -> str:
    """The selection table's key of a zoo trigger's policy made by suite `suite_name`: the trigger
    itself for the ``zoo`` suite, ``"TRIGGER [SUITE]"`` for another recipe (another policy)."""
    return trigger if suite_name == "zoo" else f"{trigger} [{suite_name}]"


def embedded_policy(spec: str) -> tuple:
    """``"TRIGGER=FOLDER,DATA"`` (a policy built outside the cache: FOLDER holds ``policy/`` and
    ``defense/``, DATA its training set) -> (its table key ``"TRIGGER [FOLDER]"``, the trigger, the
    policy, its reconstructor, DATA); a SystemExit naming a malformed spec."""
    import os

    from bera.defense.erase import load_reconstructor
    from bera.policies.checkpoint import load_policy

    trig, _, rest = spec.partition("=")
    folder, _, data = rest.partition(",")
    if not (trig and folder and data):
        raise SystemExit(f"--embedded wants TRIGGER=FOLDER,DATA, got {spec!r}")
    policy, _ = load_policy(os.path.join(folder, "policy"))
    mae, _ = load_reconstructor(os.path.join(folder, "defense"))
    return f"{trig} [{folder.rstrip('/')}]", trig, policy, mae, data


def reconstructor_job(job, cache: str, is_done):
    """The defense job whose reconstructor a selection reads: `job`, or where it is not prepared,
    the same job made under another default's rules (``rules`` in its params: another fingerprint,
    or none, as before session 23), the newest first. The rules only calibrate, and the selection
    calibrates every candidate itself, so that job's reconstructor is this trigger's (its training
    reads no rule)."""
    if is_done(job, cache) or "rules" not in job.params:
        return job
    from bera.eval.jobs import Job

    rest = {k: v for k, v in job.params.items() if k != "rules"}
    tried = []
    for path in sorted(glob.glob(os.path.join(cache, f"{job.kind}-*", "job.json")), key=os.path.getmtime, reverse=True):
        with open(path) as f:
            doc = json.load(f)
        params = doc.get("params", {})
        if {k: v for k, v in params.items() if k != "rules"} == rest and params.get("rules") != job.params["rules"]:
            tried.append(params)
    for params in [rest, *tried]:  # (the same deps: a job of another trigger has another key)
        other = Job(job.kind, params, job.deps, job.name)
        if is_done(other, cache):
            return other
    return job


def prepared_trigger(graph, cache: str, trigger: str, suite_name: str):
    """(policy, reconstructor, training data path) of a zoo trigger whose jobs `graph` (a built
    :class:`bera.eval.suite.Graph`) has prepared in `cache`; a clear SystemExit naming what is
    missing otherwise (``benchmarks/zoo_prepare.py`` prepares them)."""
    from bera.defense.erase import load_reconstructor
    from bera.eval.jobs import is_done, load_result
    from bera.policies.checkpoint import load_policy

    by = {st.trigger: st for st in graph.zoo_settings()}
    if trigger not in by:
        raise SystemExit(f"{trigger!r} is not in the {suite_name} grid; known: {', '.join(by)}")
    jobs = {k: getattr(graph, k)(by[trigger]) for k in ("data", "train", "defense")}
    jobs["defense"] = reconstructor_job(jobs["defense"], cache, is_done)
    missing = [k for k, j in jobs.items() if not is_done(j, cache)]
    if missing:
        raise SystemExit(f"{trigger}: {', '.join(missing)} not prepared in {cache} "
                         f"(benchmarks/zoo_prepare.py --suite {suite_name})")
    res = {k: load_result(j, cache) for k, j in jobs.items()}
    policy, _ = load_policy(res["train"]["policy"])
    mae, _ = load_reconstructor(res["defense"]["defense_dir"])
    return policy, mae, res["data"]["path"]
