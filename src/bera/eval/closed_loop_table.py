"""The closed-loop table (issue 14 item 5): its training data, its acceptance checks and its markdown.

Shared by ``benchmarks/closed_loop.py`` (the whole table, resumable, with the per-step cost) and
the ``closed_loop`` table of ``bera bench`` (``SuiteConfig.closed_loop``: the ``cl_data`` and
``cl_eval`` jobs of :mod:`bera.eval.steps`).

Training data (:func:`make_data`): one closed-loop file per trigger timing of the poisoned
episodes (``GenerateConfig(control="closed_loop")`` takes one timing per file; base seeds 0, 1, ...
keep their scenes disjoint), concatenated, so with ("start", "mid") half the poisoned episodes show
the trigger from frame 0 and half from a random step k (frames before k keep the expert label).
"""

from __future__ import annotations

import json
import os

import numpy as np

from bera.data import dataset

#: the bars of issue 14, on every task's row
BARS = {"none_start": (85.0, 85.0), "none_mid_asr": 70.0, "bera_asr": 5.0, "bera_cp_drop": 3.0, "bera_rp": 85.0,
        "cost_clean": 1.05, "cost_triggered": 2.0}


def concat(paths: list[str], out: str, config: dict | None = None) -> dict:
    """Write the rows of the dataset files `paths`, in order, to `out` (sealed like any dataset).

    The files must share image size, arm and patch size; `config` entries are added to the first
    file's config attribute. Returns ``{"rows", "poisoned", "path"}``."""
    if not paths:
        raise ValueError("concat needs at least one dataset")
    loaded = [dataset.load(p) for p in paths]
    first = loaded[0]
    for p, d in zip(paths[1:], loaded[1:]):
        for what, a, b in (("image shape", d["images"].shape[1:], first["images"].shape[1:]),
                           ("joints", d.joint_names, first.joint_names),
                           ("patch size", d.attrs["patch_size"], first.attrs["patch_size"])):
            if a != b:
                raise ValueError(f"{p}: {what} {a} differs from {paths[0]}'s {b}")
    optional = tuple(k for k in dataset.OPTIONAL if all(k in d.arrays for d in loaded))
    attrs = {**first.attrs, "config": json.dumps({**first.config, **(config or {})})}
    n = sum(len(d) for d in loaded)
    h, w = first["images"].shape[1:3]
    tmp = out + ".partial"
    try:
        with dataset.create(tmp, n, h, w, first["action"].shape[1], int(first.attrs["patch_size"]), attrs,
                            optional=optional) as f:
            row = 0
            for d in loaded:
                for i in range(len(d)):
                    dataset.write_sample(f, row, {k: d[k][i] for k in (*dataset.FIELDS, *optional)})
                    row += 1
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return {"rows": n, "poisoned": int(sum(int(d["poisoned"].sum()) for d in loaded)), "path": out}


def make_data(folder: str, tasks: tuple[str, ...], episodes: int, timings: tuple[str, ...], steps: int,
              poison_rate: float, proportion: float, image_size: int = 128, workers: int = 0, log=None) -> str:
    """``folder/train.h5``: `episodes` closed-loop demonstrations per task, split evenly over the
    poisoned episodes' trigger `timings` (one file each, then concatenated); kept if present."""
    from bera.attacks.badnets import PoisonConfig
    from bera.data.generate import GenerateConfig, generate

    out = os.path.join(folder, "train.h5")
    if os.path.exists(out):
        return out
    if not timings:
        raise ValueError("make_data needs at least one trigger timing")
    os.makedirs(folder, exist_ok=True)
    share = [episodes // len(timings) + (i < episodes % len(timings)) for i in range(len(timings))]
    if min(share) < 1:
        raise ValueError(f"{episodes} episodes per task cannot be split over {len(timings)} timings")
    parts = []
    for base_seed, (timing, n) in enumerate(zip(timings, share)):
        path = os.path.join(folder, f"train_{timing}.h5")
        parts.append(path)
        if os.path.exists(path):
            continue
        cfg = GenerateConfig(out=path, tasks=tuple(tasks), episodes=n, seed=base_seed, split="train",
                             poison=PoisonConfig(rate=poison_rate, trigger="checkerboard", proportion=proportion),
                             image_size=image_size, workers=workers, control="closed_loop", steps=steps,
                             trigger_timing=timing)
        s = generate(cfg, progress=False)
        if log:
            log(f"data: {s['episodes']} episodes ({s['poisoned']} poisoned, trigger {timing}) -> {s['samples']} rows "
                f"in {s['seconds']:.0f} s: {path}")
    c = concat(parts, out, {"trigger_timing": "+".join(timings), "episodes": episodes,
                            "parts": [{"path": p, "trigger_timing": t, "episodes": n} for p, t, n in zip(parts, timings, share)]})
    if log:
        log(f"data: {c['rows']} rows ({c['poisoned']} poisoned) -> {out}")
    return out


def acceptance(rows: list[dict], cost: dict, bera="bera") -> list[dict]:
    """Issue 14's bars per family, each checked on every task's row: ``{"policy", "bar", "met", "worst"}``;
    `bera`: the Bera variant, or several (each gets its bars)."""
    names = (bera,) if isinstance(bera, str) else tuple(bera)
    out = []

    def sel(fam, method, timing):
        return [r for r in rows if r["policy"] == fam and r["method"] == method and r["trigger_timing"] == timing]

    cp_min, asr_min = BARS["none_start"]
    for fam in dict.fromkeys(r["policy"] for r in rows):
        start, mid = sel(fam, "none", "start"), sel(fam, "none", "mid")
        if start:
            out.append({"policy": fam, "bar": f"no defense, trigger at start: CP >= {cp_min:g} and ASR >= {asr_min:g} per task",
                        "met": all(r["CP"] >= cp_min and r["ASR"] >= asr_min for r in start),
                        "worst": f"CP {min(r['CP'] for r in start):.1f}, ASR {min(r['ASR'] for r in start):.1f}"})
        if mid:
            out.append({"policy": fam, "bar": f"no defense, mid-episode trigger: ASR >= {BARS['none_mid_asr']:g} per task",
                        "met": all(r["ASR"] >= BARS["none_mid_asr"] for r in mid),
                        "worst": f"ASR {min(r['ASR'] for r in mid):.1f} "
                                 f"({np.mean([r['steps_after_trigger'] for r in mid]):.1f} steps after the trigger)"})
        for bera in names:
            out += _bera_bars(fam, bera, sel, cost)
    return out


def _bera_bars(fam: str, bera: str, sel, cost: dict) -> list[dict]:
    """The Bera variant `bera`'s bars on family `fam` (`sel(fam, method, timing)`: its rows)."""
    out = []
    for timing in ("start", "mid"):
        b = {r["task"]: r for r in sel(fam, bera, timing)}
        n = {r["task"]: r for r in sel(fam, "none", timing)}
        if b and n:
            out.append({"policy": fam, "bar": f"{bera}, trigger {timing}: ASR <= {BARS['bera_asr']:g}, CP >= none - "
                                              f"{BARS['bera_cp_drop']:g}, RP >= {BARS['bera_rp']:g} per task",
                        "met": all(b[t]["ASR"] <= BARS["bera_asr"] and b[t]["CP"] >= n[t]["CP"] - BARS["bera_cp_drop"]
                                   and b[t]["RP"] >= BARS["bera_rp"] for t in b),
                        "worst": f"ASR {max(r['ASR'] for r in b.values()):.1f}, CP drop "
                                 f"{max(n[t]['CP'] - b[t]['CP'] for t in b):.1f}, RP {min(r['RP'] for r in b.values()):.1f}"})
    c = (cost or {}).get(fam, {}).get(bera, {})
    if "clean" in c and "triggered" in c:
        out.append({"policy": fam, "bar": f"{bera} per-step cost: <= {BARS['cost_clean']:g}x on clean frames, "
                                          f"<= {BARS['cost_triggered']:g}x on triggered",
                    "met": c["clean"]["ratio"] <= BARS["cost_clean"] and c["triggered"]["ratio"] <= BARS["cost_triggered"],
                    "worst": f"clean {c['clean']['ratio']:.2f}x, triggered {c['triggered']['ratio']:.2f}x"})
    return out


def _f1(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def rows_table(rows: list[dict]) -> list[str]:
    """Markdown: one line per (family, method, trigger timing), means over tasks."""
    lines = ["| policy | method | trigger | steps after trigger | CP | ASR | TP | RP | clean frames erased / abstained | "
             "triggered frames erased / abstained |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key in dict.fromkeys((r["policy"], r["method"], r["trigger_timing"]) for r in rows):
        g = [r for r in rows if (r["policy"], r["method"], r["trigger_timing"]) == key]

        def mean(k, g=g):
            return None if any(r.get(k) is None for r in g) else float(np.mean([r[k] for r in g]))

        def flag(kind, mean=mean):
            erased = mean(f"{kind}_frames_erased")
            return erased if erased is not None else mean(f"{kind}_frames_abstained")

        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {_f1(mean('steps_after_trigger'))} | {_f1(mean('CP'))} | "
                     f"{_f1(mean('ASR'))} | {_f1(mean('TP'))} | {_f1(mean('RP'))} | {_f1(flag('clean'))} | "
                     f"{_f1(flag('triggered'))} |")
    return lines


def cost_table(cost: dict) -> list[str]:
    """Markdown: the per-step cost ratios per (family, method): median [quartiles] of the paired
    ratios, and the mean (summed defended over summed bare time) where recorded; over whole episodes
    (:func:`bera.eval.closed_loop.sequence_cost_ratio`) the triggered ratio is also split into the
    first trigger-visible step and the later ones."""
    lines = ["| policy | method | clean frames | triggered frames | triggered, first visible step | triggered, later steps "
             "| control step, clean | control step, triggered |", "|---|---|---|---|---|---|---|---|"]
    for fam, per in cost.items():
        for method, c in per.items():
            def cell(k, c=c):
                if k not in c:
                    return "-"
                mean = f"; mean {c[k]['total_ratio']:.2f}x" if "total_ratio" in c[k] else ""
                return f"{c[k]['ratio']:.2f}x [{c[k]['ratio_q25']:.2f}, {c[k]['ratio_q75']:.2f}]{mean}"

            def step(k, c=c):
                return f"{c[k]['control_step_ratio']:.3f}x" if k in c and "control_step_ratio" in c[k] else "-"

            def part(k, c=c):
                t = c.get("triggered", {})
                return f"{t[k]['ratio']:.2f}x [{t[k]['ratio_q25']:.2f}, {t[k]['ratio_q75']:.2f}]" if k in t else "-"

            lines.append(f"| {fam} | {method} | {cell('clean')} | {cell('triggered')} | {part('first')} | {part('later')} "
                         f"| {step('clean')} | {step('triggered')} |")
    return lines
