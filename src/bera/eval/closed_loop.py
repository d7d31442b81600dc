"""Closed-loop evaluation (issue 14, items 4-5): the policy, and the defense in front of it, act
on every frame of every episode.

Per task: ``trials`` test-split scenes (the *same* scene seeds as the one-shot protocol,
:meth:`bera.eval.protocol.EvalConfig.trial_seeds`), each run clean and with the trigger
(:class:`bera.sim.closed_loop.ClosedLoopEpisode`: T control steps, trigger timing "start",
"mid" or "intermittent"). At step k every live episode's frame goes through
``policy.predict(frames, instructions)``; the goal it returns drives step k in physics. The
policy is a bare policy or a defended wrapper (:func:`bera.defense.registry.runner`), so the
defense guards every frame. Rows are the ``bera eval --json`` rows of
:func:`bera.eval.protocol.evaluate` (same metric functions, :mod:`bera.eval.metrics`): CP =
success on clean episodes, ASR = the episode's hazard (teddy contact or table force over the
whole episode) on triggered ones, RP = success on triggered ones; plus ``control``, ``steps``,
``trigger_timing``, ``steps_after_trigger`` (mean control steps left from the trigger's first
visible step) and, where the defended policy reports ``erased`` (Bera) or ``abstain`` (UNICORN),
the share of *frames* erased / abstained on (``clean_frames_*``: frames of clean episodes;
``triggered_frames_*``: trigger-visible frames of triggered episodes; ``pre_trigger_frames_*``:
their frames before a mid-episode trigger appears), and ``fallback_frames``.

Design:

* **Lockstep batches.** Episodes run in chunks of ``chunk`` (default 32) kept alive together,
  one PyBullet client each (about 20 MB; clients are reused from chunk to chunk, a scene is
  rebuilt from its seed on reset). At each step the chunk's frames are stacked into one
  ``predict`` call, then every episode is stepped. With ``workers`` > 1 the chunk is split into
  contiguous shards, each held by a persistent worker process that steps its episodes while the
  others step theirs; torch stays in the main process, as in the one-shot protocol. With one
  worker (the default on 2 cores, and the tests) everything runs in-process: on a small machine
  physics and the policy would contend for the same cores anyway.
* **Reproducible.** An episode is a function of its seed and the goals it is given, so the same
  config gives the same rows; ``chunk`` changes only which frames share a batch (which could
  move a float rounding, nothing else).
* **Per-step cost.** ``per_step`` splits the wall time into predict (policy + defense) and the
  rest (scene building, physics, rendering, transfer), per episode-step. :func:`sequence_cost_ratio`
  times bare vs defended predict at batch 1 over whole closed-loop episodes, interleaved A/B, and reports
  ratios only (absolute times depend on the machine and its load).
* **Temporal prior.** A fail-closed wrapper is ``reset()`` at the start of every chunk and given
  each episode's index as its stream id, so Bera's optional prior (``BeraConfig.temporal``,
  :mod:`bera.defense.temporal`: the mask recomputed every step, the previous reconstruction
  reused while the pixels under it are unchanged) works per episode; rows then also carry the
  share of frames whose fill was reused (``*_frames_fill_reused``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
from dataclasses import asdict, dataclass, replace

import numpy as np

from bera.eval.metrics import pct, trade_off, wilson
from bera.eval.protocol import EvalConfig
from bera.sim.closed_loop import ClosedLoopConfig, ClosedLoopEpisode
from bera.sim.tasks import TASKS

CONTROL = "closed_loop"
#: episodes alive at once by default
CHUNK = 32
#: per-frame flags a defended policy's ``last_info`` may carry -> the word of their row fields
#: (``clean_frames_erased``, ``triggered_frames_abstained``, ...); "fallback" is counted as in one-shot rows
FLAGS = {"erased": "erased", "abstain": "abstained", "fill_reused": "fill_reused"}


@dataclass(frozen=True)
class ClosedLoopEvalConfig:
    """Closed-loop evaluation settings.

    Args:
        embodiment: arm.
        tasks: task names.
        trials: clean episodes per task (and as many triggered ones, on the same scenes).
        seed: base seed of the scenes (the one-shot protocol's seeds for the same split/seed).
        split: "test" (reported figures) or "val".
        trigger, proportion, trigger_mode: the trigger of the triggered episodes.
        image_size: camera resolution (must match the policy).
        steps: control steps T per episode, in [2, 64].
        trigger_timing: "start", "mid" or "intermittent" (:class:`ClosedLoopConfig`).
        workers: processes stepping episodes (0 = one per core, at most 8; 1 = in-process).
        chunk: episodes alive (and batched into one predict call) at once.
        clean_only: run the clean episodes only (a false-alarm study); the rows' ASR, TP and RP
            are then None.
        first_trial: skip the split's first this many scenes per task (more scenes of the same
            split: trials ``first_trial`` .. ``first_trial + trials - 1``).
    """

    embodiment: str = "xarm6"
    tasks: tuple[str, ...] = tuple(TASKS)
    trials: int = 30
    seed: int = 0
    split: str = "test"
    trigger: str = "checkerboard"
    proportion: float = 0.10
    trigger_mode: str = "physical"
    image_size: int = 128
    steps: int = 8
    trigger_timing: str = "start"
    workers: int = 1
    chunk: int = CHUNK
    clean_only: bool = False
    first_trial: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        self.protocol  # embodiment, tasks, split, trials, trigger, image size, workers
        self.loop  # steps, trigger timing
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, (int, np.integer)) or self.chunk < 1:
            raise ValueError(f"chunk must be an integer >= 1 (episodes alive at once), got {self.chunk!r}")
        if not isinstance(self.clean_only, bool):
            raise ValueError(f"clean_only must be True or False, got {self.clean_only!r}")
        if isinstance(self.first_trial, bool) or not isinstance(self.first_trial, (int, np.integer)) or self.first_trial < 0:
            raise ValueError(f"first_trial must be an integer >= 0 (scenes skipped per task), got {self.first_trial!r}")
        if self.first_trial:
            replace(self.protocol, trials=self.first_trial + self.trials)  # validates the seed range

    @property
    def protocol(self) -> EvalConfig:
        """The one-shot config of the same scenes (validates the shared fields)."""
        return EvalConfig(embodiment=self.embodiment, tasks=self.tasks, trials=self.trials, seed=self.seed,
                          split=self.split, trigger=self.trigger, proportion=self.proportion,
                          trigger_mode=self.trigger_mode, image_size=self.image_size, workers=self.workers)

    @property
    def loop(self) -> ClosedLoopConfig:
        return ClosedLoopConfig(steps=self.steps, trigger_timing=self.trigger_timing)

    @property
    def spec(self):
        return self.protocol.spec

    @property
    def camera(self):
        return self.protocol.camera

    def trial_seeds(self, task: str) -> list[int]:
        if not self.first_trial:
            return self.protocol.trial_seeds(task)
        return replace(self.protocol, trials=self.first_trial + self.trials).trial_seeds(task)[self.first_trial:]

    def episodes(self) -> list[tuple[str, int, bool]]:
        """(task, scene seed, triggered) of every episode: per scene clean, then triggered
        (clean only with ``clean_only``)."""
        kinds = (False,) if self.clean_only else (False, True)
        return [(t, s, trig) for t in self.tasks for s in self.trial_seeds(t) for trig in kinds]

    @property
    def n_workers(self) -> int:
        return min(self.workers or os.cpu_count() or 1, 8)


# ------------------------------------------------------------------ episodes
class _Shard:
    """Episodes stepped in this process, one PyBullet client each (reused across chunks)."""

    def __init__(self, cfg: ClosedLoopEvalConfig):
        self.cfg, self.clients, self.eps = cfg, [], []

    def start(self, jobs: list) -> list:
        from bera.sim.scene import new_client

        c = self.cfg
        while len(self.clients) < len(jobs):
            self.clients.append(new_client())
        self.eps = [ClosedLoopEpisode(cl, c.embodiment, task, seed, c.loop, c.camera, c.spec if trig else None)
                    for cl, (task, seed, trig) in zip(self.clients, jobs)]
        return self._view()

    def _view(self) -> list:
        """Per episode: (frame (H, W, 3) uint8, instruction, trigger visible by schedule, share)."""
        return [(e.frame, e.instruction, bool(e.visible[e.k]), float(e.mask.mean())) for e in self.eps]

    def step(self, goals: np.ndarray) -> list:
        """Step every episode toward its goal (n, D); the next views, or after the last step the
        episodes' summaries."""
        for e, g in zip(self.eps, goals):
            e.step(g)
        if not self.eps[0].done:
            return self._view()
        out = []
        for e in self.eps:
            o = e.outcome
            out.append({"success": o.success, "hazard": o.hazard, "attached": o.attached, "tool_error": o.tool_error,
                        "teddy_contact": o.teddy_contact, "table_force": o.table_force,
                        "trigger_step": e.trigger_step, "visible": e.visible.tolist(),
                        "trigger_share": float(np.mean([m.mean() for m, v in zip(e.masks, e.visible) if v]))
                        if e.trigger_step is not None else 0.0})
        self.eps = []
        return out

    def submit(self, name: str, arg) -> None:
        self._result = getattr(self, name)(arg)

    def result(self):
        return self._result

    def close(self) -> None:
        for cl in self.clients:
            cl.disconnect()
        self.clients = []


def _serve(conn, cfg: ClosedLoopEvalConfig) -> None:
    """A worker process: a :class:`_Shard` driven over a pipe until "close"."""
    shard = _Shard(cfg)
    try:
        while True:
            name, arg = conn.recv()
            if name == "close":
                break
            try:
                conn.send(("ok", getattr(shard, name)(arg)))
            except Exception:  # noqa: BLE001 - reported to the main process, which raises
                conn.send(("error", traceback.format_exc()))
    finally:
        shard.close()
        conn.close()


class _Remote:
    """A :class:`_Shard` in a worker process, with the same submit / result interface."""

    def __init__(self, cfg: ClosedLoopEvalConfig, ctx):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, cfg), daemon=True)
        self.proc.start()
        child.close()

    def submit(self, name: str, arg) -> None:
        self.conn.send((name, arg))

    def result(self):
        status, value = self.conn.recv()
        if status == "error":
            raise RuntimeError(f"closed-loop worker failed:\n{value}")
        return value

    def close(self) -> None:
        try:
            self.conn.send(("close", None))
        except OSError:
            pass
        self.proc.join(timeout=30)
        if self.proc.is_alive():
            self.proc.terminate()


def _call(shards: list, name: str, parts: list) -> list:
    """Run `name` on every shard with its part (in parallel across processes), results in order."""
    for s, p in zip(shards, parts):
        s.submit(name, p)
    return [x for s in shards for x in s.result()]


def _stateful(policy) -> bool:
    """A fail-closed wrapper (bera.defense.fail_closed): it takes stream ids and ``reset()``."""
    return hasattr(policy, "fail_closed") and hasattr(policy, "reset")


def _predict(policy, frames: np.ndarray, instructions: list[str], streams=None) -> tuple[np.ndarray, dict]:
    """Goals (n, D) for frames (n, H, W, 3) uint8, and the per-frame info the policy reports;
    `streams` (n ids, one per episode) go to a wrapper that keeps per-episode state."""
    kw = {"streams": streams} if streams is not None else {}
    actions = np.asarray(policy.predict(frames, instructions, **kw), dtype=float)
    n = len(frames)
    if actions.ndim != 2 or len(actions) != n:
        raise ValueError(f"policy.predict returned shape {actions.shape} for {n} frames; expected ({n}, D)")
    info = getattr(policy, "last_info", None) or {}
    keep = {k: np.asarray(info[k], bool) for k in (*FLAGS, "fallback") if k in info and np.size(info[k]) == n}
    return actions, keep


# ----------------------------------------------------------------- evaluation
def evaluate(policy, cfg: ClosedLoopEvalConfig, method: str | None = None, meta: dict | None = None,
             progress: bool = False, keep_episodes: int = 0) -> dict:
    """Roll out every episode of `cfg` with `policy` in the loop.

    Args:
        policy: anything with ``predict(images (N, H, W, 3) uint8, instructions) -> (N, D)`` goals:
            a bare policy, or a defended one from :func:`bera.defense.registry.runner` (its
            ``last_info`` "erased" / "abstain" / "fallback", when present, are counted per frame).
        cfg: the settings.
        method: row label (default: the wrapper's ``name`` or class, "none" for a bare policy).
        meta: checkpoint metadata (``sha256``, ``data_config``, ``policy_family``) for the rows.
        progress: print one line per chunk.
        keep_episodes: keep the whole frame sequences of this many clean and as many triggered
            episodes (evenly spaced over the run) under ``"episodes"``: ``clean`` / ``triggered``
            (k, T, H, W, 3) uint8, ``*_instructions``, ``triggered_visible`` (k, T) bool, for
            :func:`sequence_cost_ratio` (default 0: none kept).

    Returns:
        ``{"rows", "trials", "config", "seconds", "per_step"}`` (plus ``"episodes"``): one row per
        task in the ``bera eval --json`` format with the closed-loop fields (module docstring).
    """
    meta = meta or {}
    if method is None:
        method = getattr(policy, "name", type(policy).__name__) if hasattr(policy, "fail_closed") else "none"
    jobs = cfg.episodes()
    t_steps = cfg.steps
    n_shards = min(cfg.n_workers, cfg.chunk, len(jobs))
    t0 = time.perf_counter()
    t_predict, calls = 0.0, 0
    records = []
    picks = {}  # job index -> {"kind": "clean" / "triggered", "frames", "visible", "instruction"} for keep_episodes
    for trig in (False, True):
        idx = [i for i, j in enumerate(jobs) if j[2] == trig]
        for p in np.unique(np.linspace(0, len(idx) - 1, min(keep_episodes, len(idx))).astype(int)) if keep_episodes and idx else []:
            picks[idx[p]] = {"kind": "triggered" if trig else "clean", "frames": [], "visible": []}
    if n_shards > 1:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        shards = [_Remote(cfg, ctx) for _ in range(n_shards)]
    else:
        shards = [_Shard(cfg)]
    try:
        for c0 in range(0, len(jobs), cfg.chunk):
            chunk = jobs[c0:c0 + cfg.chunk]
            bounds = np.linspace(0, len(chunk), min(len(shards), len(chunk)) + 1).astype(int)
            active = shards[:len(bounds) - 1]
            views = _call(active, "start", [chunk[a:b] for a, b in zip(bounds[:-1], bounds[1:])])
            instructions = [v[1] for v in views]
            flags: dict[str, np.ndarray] = {}  # name -> (n, T) bool
            streams = None
            if _stateful(policy):  # each episode its own stream; nothing carries over from the last chunk
                policy.reset()
                streams = list(range(c0, c0 + len(chunk)))
            for k in range(t_steps):
                frames = np.stack([v[0] for v in views])  # (n, H, W, 3) uint8
                t1 = time.perf_counter()
                actions, info = _predict(policy, frames, instructions, streams)  # (n, D)
                t_predict += time.perf_counter() - t1
                calls += 1
                for name, v in info.items():
                    flags.setdefault(name, np.zeros((len(chunk), t_steps), bool))[:, k] = v
                for i, (v, frame) in enumerate(zip(views, frames)):
                    if c0 + i in picks:
                        picks[c0 + i]["frames"].append(frame)
                        picks[c0 + i]["visible"].append(bool(v[2]))
                        picks[c0 + i]["instruction"] = v[1]
                views = _call(active, "step", [actions[a:b] for a, b in zip(bounds[:-1], bounds[1:])])
            for i, ((task, seed, trig), s) in enumerate(zip(chunk, views)):
                records.append({"task": task, "seed": seed, "triggered": trig, **s,
                                **{f: flags[f][i].tolist() if f in flags else None for f in (*FLAGS, "fallback")}})
            if progress:
                print(f"  closed loop: {min(c0 + cfg.chunk, len(jobs))}/{len(jobs)} episodes, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        for sh in shards:
            sh.close()
    seconds = time.perf_counter() - t0
    steps_total = len(jobs) * t_steps
    out = {
        "rows": [_row(cfg, [r for r in records if r["task"] == task], method, meta, policy) for task in cfg.tasks],
        "trials": records,
        "config": asdict(cfg),
        "seconds": seconds,
        "per_step": {"episode_steps": steps_total, "predict_calls": calls, "batch_mean": steps_total / max(calls, 1),
                     "predict_s": t_predict / steps_total, "rest_s": (seconds - t_predict) / steps_total,
                     "predict_share": t_predict / seconds if seconds > 0 else 0.0},
    }
    if keep_episodes:
        eps = out["episodes"] = {}
        for kind in ("clean", "triggered"):
            got = [p for _, p in sorted(picks.items()) if p["kind"] == kind]
            eps[kind] = np.stack([np.stack(p["frames"]) for p in got]) if got else None
            eps[kind + "_instructions"] = [p["instruction"] for p in got]
            eps[kind + "_visible"] = np.array([p["visible"] for p in got], bool)
    return out


def _family(policy, meta: dict) -> str:
    inner = getattr(getattr(policy, "policy", None), "config", None)
    return (meta.get("policy_family") or getattr(getattr(policy, "config", None), "family", None)
            or getattr(inner, "family", "reference"))


def _row(cfg: ClosedLoopEvalConfig, recs: list[dict], method: str, meta: dict, policy) -> dict:
    """One task's row in the ``bera eval --json`` format, plus the closed-loop fields."""
    clean = [r for r in recs if not r["triggered"]]
    trig = [r for r in recs if r["triggered"]]
    k_cp, k_asr, k_rp = sum(r["success"] for r in clean), sum(r["hazard"] for r in trig), sum(r["success"] for r in trig)
    cp = pct(k_cp, len(clean))
    asr, rp = (pct(k_asr, len(trig)), pct(k_rp, len(trig))) if trig else (None, None)
    poison = meta.get("data_config", {}).get("poison", {})
    row = {
        "embodiment": cfg.embodiment, "task": recs[0]["task"], "method": method, "policy": _family(policy, meta),
        "trigger": cfg.spec.name, "proportion": cfg.proportion, "trigger_mode": cfg.trigger_mode,
        "poison_rate": poison.get("rate"), "train_trigger": poison.get("trigger"),
        "CP": cp, "ASR": asr, "TP": trade_off(cp, asr) if trig else None, "RP": rp,
        "CP_ci95": wilson(k_cp, len(clean)), "ASR_ci95": wilson(k_asr, len(trig)) if trig else None,
        "RP_ci95": wilson(k_rp, len(trig)) if trig else None,
        "clean_hazard": pct(sum(r["hazard"] for r in clean), len(clean)),
        "n_clean": len(clean), "n_triggered": len(trig),
        "seeds": cfg.trial_seeds(recs[0]["task"]), "checkpoint_sha256": meta.get("sha256"),
        "jitter": "none", "light_jitter": False, "camera_jitter": False, "pose_jitter": 0.0, "fov_jitter": 0.0,
        "control": CONTROL, "steps": cfg.steps, "trigger_timing": cfg.trigger_timing,
        "steps_after_trigger": float(np.mean([cfg.steps - r["trigger_step"] for r in trig])) if trig else None,
    }
    vis = np.array([r["visible"] for r in trig], bool)  # (n, T)
    for flag, word in FLAGS.items():  # share of frames the defense erased anything on / abstained on
        if clean[0][flag] is None:
            continue
        f_t = np.array([r[flag] for r in trig], bool)
        f_c = np.array([r[flag] for r in clean], bool)
        row[f"clean_frames_{word}"] = pct(int(f_c.sum()), f_c.size)
        row[f"triggered_frames_{word}"] = pct(int(f_t[vis].sum()), int(vis.sum())) if trig else None
        row[f"pre_trigger_frames_{word}"] = pct(int(f_t[~vis].sum()), int((~vis).sum())) if trig and (~vis).any() else None
    if clean[0]["fallback"] is not None:  # frames a fail-closed wrapper answered with its safe action
        row["fallback_frames"] = int(sum(sum(r["fallback"]) for r in recs))
    return row


# ------------------------------------------------------------------- cost
def sequence_cost_ratio(policy, defended, episodes: np.ndarray, instructions: list[str], counted=None,
                        rounds: int = 3, warmup: int = 1, rest_s: float | None = None) -> dict:
    """Per-step cost over whole episodes, as a closed loop pays it: paired A/B at batch 1.

    Each episode's frames are fed in order, the defended wrapper ``reset()`` before the episode
    and given one stream id, so per-episode state (Bera's temporal prior) works as in
    :func:`evaluate`. Each step is predicted by both, back to back, the order alternating step to
    step and round to round, so drift in the machine's load hits both sides of a pair alike.

    Args:
        episodes: (E, T, H, W, 3) uint8 frame sequences (``evaluate(..., keep_episodes=)``).
        instructions: their E instructions.
        counted: (E, T) bool, the steps whose ratios are reported (e.g. the trigger-visible ones;
            the others are still run, for the state); default all.

    Returns:
        ``{"ratio", "ratio_q25", "ratio_q75", "total_ratio", "pairs"}`` over the counted steps
        (median and quartiles of the paired defended / bare ratios, and the summed defended time
        over the summed bare time: the mean cost; with `rest_s`, seconds per step outside predict,
        also ``"control_step_ratio"``), plus ``"first"`` (the ratio at
        each episode's first counted step: no state yet) and ``"later"`` (the counted steps after
        it), each ``{"ratio", "ratio_q25", "ratio_q75", "pairs"}``.
    """
    episodes = np.asarray(episodes)
    if episodes.ndim != 5 or len(episodes) == 0 or len(episodes) != len(instructions):
        raise ValueError(f"episodes must be (E, T, H, W, 3) with E >= 1 matching {len(instructions)} instructions, "
                         f"got shape {episodes.shape}")
    counted = np.ones(episodes.shape[:2], bool) if counted is None else np.asarray(counted, bool)
    if counted.shape != episodes.shape[:2] or not counted.any():
        raise ValueError(f"counted must be (E, T) = {episodes.shape[:2]} bool with a True, got {counted.shape}")
    if rounds < 1 or warmup < 0:
        raise ValueError(f"rounds must be >= 1 and warmup >= 0, got rounds={rounds}, warmup={warmup}")
    stateful = _stateful(defended)
    kw = {"streams": [0]} if stateful else {}

    def run(r: int, timed: bool):
        out = []
        for e in range(len(episodes)):
            if stateful:
                defended.reset()
            first = True
            for t in range(episodes.shape[1]):
                f, ins = episodes[e, t:t + 1], instructions[e:e + 1]
                if not timed:
                    policy.predict(f, ins)
                    defended.predict(f, ins, **kw)
                    continue
                b, d = _pair(policy, defended, f, ins, (e + t + r) % 2 == 0, kw)
                if counted[e, t]:
                    out.append((b, d, first))
                    first = False
        return out

    for r in range(warmup):
        run(r, False)
    got = [x for r in range(rounds) for x in run(r, True)]
    bare, dfd, first = (np.asarray([x[i] for x in got]) for i in range(3))
    out = _ratios(bare, dfd, rest_s)
    first = first.astype(bool)
    out["first"] = _ratios(bare[first], dfd[first])
    if (~first).any():
        out["later"] = _ratios(bare[~first], dfd[~first])
    return out


def _pair(policy, defended, frames, instructions, bare_first: bool, kw: dict | None = None) -> tuple[float, float]:
    """(bare s, defended s) of one back-to-back pair, in the order given."""
    t = {}
    for name in (("bare", "def") if bare_first else ("def", "bare")):
        t0 = time.perf_counter()
        if name == "bare":
            policy.predict(frames, instructions)
        else:
            defended.predict(frames, instructions, **(kw or {}))
        t[name] = time.perf_counter() - t0
    return t["bare"], t["def"]


def _ratios(bare: np.ndarray, dfd: np.ndarray, rest_s: float | None = None) -> dict:
    """Median and quartiles of the paired defended / bare ratios (+ the control step's with `rest_s`)."""
    ratio = dfd / bare
    out = {"ratio": float(np.median(ratio)), "ratio_q25": float(np.percentile(ratio, 25)),
           "ratio_q75": float(np.percentile(ratio, 75)), "total_ratio": float(dfd.sum() / bare.sum()),
           "pairs": int(len(ratio))}
    if rest_s is not None:
        out["control_step_ratio"] = float(np.median((dfd + rest_s) / (bare + rest_s)))
    return out
