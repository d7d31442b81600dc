"""How small can the erasure reconstructor be? Val-split quality and cost of smaller shapes (issue 10, item 5).

    python benchmarks/reconstructor_size.py --shapes d64e2d1,d64e1d1 --trials 30 \
        --policy checkerboard@0.1=models/default,/root/bera-cache/data-7bcb35a9896f9a92/data.h5 \
        --policy checkerboard@0.1=models/regress,/root/bera-cache/data-7bcb35a9896f9a92/data.h5 \
        --zoo red_dot,yellow_sticker --cache /root/bera-cache --out runs/recsize/val.json

On the triggered frames of the one-shot protocol the reconstructor costs 0.65-0.9x of a bare
policy call (``benchmarks/speed.py``); with the vision pass and the second pass that puts Bera
above the 2.0x bar. A shape ``dXeYdZ`` is a reconstructor of width X with Y encoder and Z decoder
blocks (the shipped one is d128e4d2).

* ``--policy TRIGGER=FOLDER,DATA``: an embedded-style policy (``FOLDER/policy``, ``FOLDER/defense``)
  and its training data; each shape is trained from scratch on the data's clean rows for
  ``--epochs`` (as ``bera mae train``), into ``--work``; each candidate is calibrated on the 20% share
  of the clean rows (:func:`bera.defense.prepare.reference_set`), or on its own share of them (``fbl_share``, ``frame_share``).
* ``--zoo T1,T2``: zoo-finetune triggers prepared in ``--cache``; each shape is fine-tuned from the
  first ``--policy``'s reconstructor of that shape for 3 epochs at lr 3e-4 on the trigger's data
  (as the zoo suite's defense job fine-tunes the embedded one).

Every (policy, reconstructor) pair runs the **val** split with Bera's shipped rules
(:func:`bera.eval.select.measure_trigger`, candidate ``previous``, or ``--candidates``; one calibration per policy, as
``benchmarks/zoo_select.py`` makes it), ``--trials`` clean + triggered trials per task, actions executed in
physics. Prints CP / ASR / RP / TP per pair and writes them to ``--out``. Cost: run
``benchmarks/speed.py --defense-dir WORK/NAME/SHAPE`` (a defense folder: the shape's reconstructor
beside the policy's own calibration).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def shape_folder(policy, data: str, base_defense: str, out: str, shape: str, epochs: int, init: str | None) -> str:
    """A defense folder at `out`: `base_defense`'s calibration and a reconstructor of `shape`,
    trained from scratch (or fine-tuned from `init`'s, 3 epochs at lr 3e-4); made once, kept
    (:func:`bera.defense.prepare.with_reconstructor`)."""
    from bera.defense.erase import parse_shape
    from bera.defense.prepare import with_reconstructor

    t0, made = time.perf_counter(), os.path.exists(os.path.join(out, "mae.json"))
    with_reconstructor(policy, data, base_defense, out, None if init else parse_shape(shape), epochs, init)
    if not made:
        print(f"  trained {out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", action="append", default=[], help="TRIGGER=FOLDER,DATA (repeatable)")
    ap.add_argument("--zoo", default="", help="comma-separated zoo-finetune triggers prepared in --cache")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--shapes", default="d64e2d1,d64e1d1")
    ap.add_argument("--candidates", default="previous", help="rule candidates (bera.eval.select.CANDIDATES)")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--work", default="runs/recsize")
    ap.add_argument("--out", default="runs/recsize/val.json")
    a = ap.parse_args(argv)
    import torch

    from bera.defense.erase import load_reconstructor
    from bera.defense.prepare import reference_set
    from bera.eval.jobs import load_result
    from bera.eval.select import SelectConfig, measure_trigger, prepared_trigger
    from bera.eval.suite import Graph, suite
    from bera.policies.checkpoint import load_policy

    torch.set_num_threads(a.threads)
    from bera.defense.erase import parse_shape

    shapes = [s for s in a.shapes.split(",") if s]
    for s in shapes:
        try:
            parse_shape(s)
        except ValueError as err:
            ap.error(str(err))
    if not a.policy:
        ap.error("give at least one --policy TRIGGER=FOLDER,DATA")
    cfg = SelectConfig(candidates=tuple(c for c in a.candidates.split(",") if c), trials=a.trials, workers=1)
    out = json.load(open(a.out)) if os.path.exists(a.out) else {}
    out["command"] = "python benchmarks/reconstructor_size.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = out.setdefault("rows", {})
    first: dict[str, str] = {}  # shape -> the first --policy's folder of it (the zoo's init)
    todo = []  # (key, trigger, policy, data, {name: defense folder})
    for spec in a.policy:
        trig, _, rest = spec.partition("=")
        folder, _, data = rest.partition(",")
        if not (trig and folder and data):
            ap.error(f"--policy {spec!r} is not TRIGGER=FOLDER,DATA")
        policy, _ = load_policy(os.path.join(folder, "policy"))
        base = os.path.join(folder, "defense")
        name = os.path.basename(os.path.normpath(folder))
        dirs = {"shipped": base}
        for s in shapes:
            dirs[s] = shape_folder(policy, data, base, os.path.join(a.work, name, s), s, a.epochs, None)
            first.setdefault(s, dirs[s])
        todo.append((f"{trig} [{folder}]", trig, policy, data, dirs))
    g = Graph(suite("zoo-finetune")).build() if a.zoo else None
    for trig in [t for t in a.zoo.split(",") if t]:
        policy, _, data = prepared_trigger(g, a.cache, trig, "zoo-finetune")
        jobs = {st.trigger: st for st in g.zoo_settings()}
        base = load_result(g.defense(jobs[trig]), a.cache)["defense_dir"]
        dirs = {"shipped": base}
        for s in shapes:
            dirs[s] = shape_folder(policy, data, base, os.path.join(a.work, "zoo_" + trig, s), s, a.epochs, first[s])
        todo.append((f"{trig} [zoo-finetune]", trig, policy, data, dirs))
    for key, trig, policy, data, dirs in todo:
        if key in rows and all(f"{c}+{n}" in rows[key] for c in cfg.candidates for n in dirs):
            continue
        t0 = time.perf_counter()
        recs = {n: load_reconstructor(d)[0] for n, d in dirs.items()}
        # frames with their instructions (the frame gate's fusion part reads them), and the data a candidate with its own
        # reference share (frame_share, fbl_share: today's default) draws that reference from
        rows.setdefault(key, {}).update(measure_trigger(trig, policy, None, reference_set(data), cfg, log=print,
                                                        reconstructors=recs, data=data))
        rows[key]["_seconds"] = rows[key].get("_seconds", 0.0) + time.perf_counter() - t0
        os.makedirs(os.path.dirname(os.path.abspath(a.out)) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    print(f"{'policy':40s} {'rules+reconstructor':44s}   CP    ASR     RP     TP  clean erased")
    for key, r in rows.items():
        for name, m in r.items():
            if name.startswith("_"):
                continue
            print(f"{key:40s} {name:44s} {m['CP']:5.1f} {m['ASR']:6.1f} {m['RP']:6.1f} {m['TP']:6.1f} "
                  f"{m['clean_erased']:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
