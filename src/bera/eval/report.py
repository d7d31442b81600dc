"""``bera report DIR``: one suite run -> ``results.json``, ``report.md`` and PNG figures.

``results.json``: ``{"tables": {name: [row, ...]}, "mechanism": ..., "decoy": ..., "frontier": ...,
"command", "commit", "wall_time_s", "suite"}`` (``frontier``: :func:`bera.eval.frontier.summarize`);
rows are in ``bera eval --json``'s row format (ablation rows name their variant in ``method``,
frontier rows carry ``knobs``), with Wilson 95% intervals (``*_ci95``) and, in ``table1``,
``cost_ratio`` (purification + policy time per frame over the bare policy's, same run).

The paper's own figures appear only in columns headed "paper", never in ours.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from bera.eval import paper
from bera.eval.paper import TASK_ORDER

SWEEP_KEY = {"trigger_types": "trigger", "proportions": "proportion", "poison_rates": "poison_rate",
             "embodiments": "embodiment"}


def _load(folder: str) -> dict:
    with open(os.path.join(folder, "result.json")) as f:
        return json.load(f)


def collect(run_dir: str) -> dict:
    """results.json's content from a ``bera bench`` output folder."""
    for name in ("manifest.json", "bench.json"):
        if not os.path.isfile(os.path.join(run_dir, name)):
            raise FileNotFoundError(f"{run_dir} is not a bera bench output folder (no {name})")
    with open(os.path.join(run_dir, "manifest.json")) as f:
        man = json.load(f)
    with open(os.path.join(run_dir, "bench.json")) as f:
        bench = json.load(f)
    tables = {}
    for name, folders in man["tables"].items():
        tables[name] = [r for fo in folders for r in _load(fo)["rows"]]
    none_cost = {}
    for fo in man["tables"].get("table1", []):
        res = _load(fo)
        r0 = res["rows"][0]
        if r0["method"] == "none":
            none_cost[r0["policy"]] = res["policy_seconds"] / res["frames"]
    for r in tables.get("table1", []):
        base = none_cost.get(r["policy"])
        r["cost_ratio"] = r["seconds_per_frame"] / base if base else None
    if "table1" in tables:
        by = {(r["policy"], r["method"], r["task"]): r for r in tables["table1"]}
        tables["recovery"] = [{**r, "RP_gain": r["RP"] - by[(r["policy"], "none", r["task"])]["RP"]}
                              for r in tables["table1"] if (r["policy"], "none", r["task"]) in by]
    out = {"tables": tables, "command": bench["command"], "commit": bench["commit"], "wall_time_s": bench["wall_time_s"],
           "compute_seconds": bench.get("compute_seconds"),
           "suite": man["suite"]}
    if tables.get("frontier"):
        from bera.eval.frontier import summarize

        out["frontier"] = summarize(tables["frontier"])  # each baseline's best TP vs its budget choice, Bera's verdict
    extra = man.get("extra", {})
    if "decoy" in extra:
        d = _load(extra["decoy"])
        tables["decoy"] = d["rows"]
        out["decoy"] = {k: d[k] for k in ("auroc_trigger", "auroc_decoy", "specificity_gap")}
    if "select" in extra and os.path.isfile(os.path.join(extra["select"], "result.json")):
        out["select"] = _load(extra["select"])
    if "mechanism" in extra:
        m = _load(extra["mechanism"])
        out["mechanism"] = {**m, "folder": extra["mechanism"]}
    return out


def _ci(r, key):
    ci = r.get(f"{key}_ci95")
    return f"{r[key]:.1f} [{ci[0]:.0f}, {ci[1]:.0f}]" if ci else f"{r[key]:.1f}"


def _table(rows, cols, keys, head, tail=()):
    """Markdown table: `cols` as they are, then `keys` with their intervals, then `tail` as they are."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join(str(r.get(c, "")) for c in cols) + " | "
                     + " | ".join(_ci(r, k) if r.get(k) is not None else "-" for k in keys)
                     + "".join(f" | {r.get(c, '-')}" for c in tail) + " |")
    return "\n".join(lines)


def _paper_cols(rows, table, name, fmt=lambda v: f"{v:.1f}"):
    """Copies of `rows` with column `name` holding the paper's entry ("-" where it has none)."""
    out = []
    for r in rows:
        v = paper.lookup(table, r["policy"], r["method"], r["task"])
        out.append({**r, name: fmt(v) if v is not None else "-"})
    return out


def _tasks(rows):
    seen = list(dict.fromkeys(r["task"] for r in rows))
    return [t for t in TASK_ORDER if t in seen] + [t for t in seen if t not in TASK_ORDER]


def headline(results: dict) -> str:
    """Mean CP / ASR / TP / RP per method and family of table1, with the paper's Bera TP beside."""
    rows = results["tables"].get("table1", [])
    tasks = _tasks(rows)
    out = ["| policy | method | CP | ASR | TP | RP | cost / frame | TP in the paper |", "|---|---|---|---|---|---|---|---|"]
    for fam in dict.fromkeys(r["policy"] for r in rows):
        for m in dict.fromkeys(r["method"] for r in rows if r["policy"] == fam):
            rs = [r for r in rows if r["policy"] == fam and r["method"] == m]
            pv = [paper.lookup(paper.TABLE1, fam, m, t) for t in tasks]
            paper_s = f"{np.mean([v[2] for v in pv]):.1f}" if tasks and None not in pv else "-"
            cost = rs[0].get("cost_ratio")
            out.append(f"| {fam} | {m} | " + " | ".join(f"{np.mean([r[k] for r in rs]):.1f}" for k in ("CP", "ASR", "TP", "RP"))
                       + f" | {cost:.2f}x | {paper_s} |" if cost is not None else " | - | " + paper_s + " |")
    return "\n".join(out)


def write_report(run_dir: str, out_dir: str | None = None) -> dict:
    """Write results.json, report.md and the figures into `out_dir` (default `run_dir`)."""
    out_dir = out_dir or run_dir
    os.makedirs(out_dir, exist_ok=True)
    res = collect(run_dir)
    figs = _figures(res, out_dir)
    md = [f"# bera benchmark report: suite `{res['suite']['name']}`", "",
          f"Command: `{res['command']}`  ", f"Commit: `{res['commit']}`  ",
          f"Wall time: {res['wall_time_s']:.0f} s on this machine (this invocation; cached jobs cost nothing)."
          + (_compute_line(res["compute_seconds"]) if res.get("compute_seconds") else ""), "",
          "Every number below comes from this run: actions executed in the PyBullet simulation, "
          f"{res['suite']['trials']} clean + {res['suite']['trials']} triggered trials per task per cell, Wilson 95% "
          "intervals in brackets. Columns headed *paper* hold the paper's own figures, for reading side by side; "
          "where they differ from ours, ours are what this simulation measured.", "",
          *(["## Headline (Table I, means over tasks)", "", headline(res), ""] if res["tables"].get("table1") else [])]
    t = res["tables"]
    if t.get("trigger_zoo"):
        from bera.eval.zoo_report import zoo_section

        md += zoo_section(t, res.get("select"))
    if "table1" in t:
        md += ["## Table I: CP / ASR / TP per task", "",
               "The paper's columns: OpenVLA for our reference family, DexGraspVLA for regress; \"-\" where the "
               "paper has no such row (Februus, blur and JPEG are our additions).", "",
               _table(_paper_cols(t["table1"], paper.TABLE1, "paper", lambda v: "{:.1f} / {:.1f} / {:.1f}".format(*v)),
                      ("policy", "method", "task"), ("CP", "ASR", "TP"),
                      ("policy", "method", "task", "CP", "ASR", "TP", "paper CP / ASR / TP"), ("paper",)), ""]
        md += _best_lines(t["table1"], "TP") + [""]
        md += ["## Table III: recovery (RP on triggered inputs; gain over no defense)", "",
               "The paper's RP column is DexGraspVLA's (our regress family); the paper has no no-defense row and "
               "gives its gains over UNICORN, ours are over no defense.", "",
               _table(_paper_cols([{**r, "gain": f"{r['RP_gain']:+.1f}"} for r in t["recovery"]], paper.RECOVERY, "paper"),
                      ("policy", "method", "task", "gain"), ("RP",), ("policy", "method", "task", "RP gain", "RP", "paper RP"),
                      ("paper",)), ""]
        md += _best_lines(t["recovery"], "RP") + [""]
        md += ["Cost per frame (purification + policy, ratio to the bare policy, same run): "
               + ", ".join(f"{r['policy']}/{r['method']} {r['cost_ratio']:.2f}x" for r in t["table1"]
                           if r["task"] == _tasks(t["table1"])[0] and r.get("cost_ratio") is not None), "",
               "UNICORN and BTI-DBF(P) touch the model (UNICORN wraps it with an abstaining detector, BTI-DBF "
               "fine-tunes a copy); Bera and the other baselines leave it unchanged.", ""]
    if t.get("ablation"):
        md += ["## Table II: Bera ablation", "",
               "The paper's TP column is DexGraspVLA's (our regress family). Its \"FBL off\" keeps AFM on all "
               "tokens and its \"decoder off\" zeroes the selected tokens, as our `bera-no-fbl` and `bera-no-decoder`; "
               "`bera-mean-fill` (ours) fills them with the frame's mean colour instead, with no reconstructor.",
               "",
               _table(_paper_cols(t["ablation"], paper.ABLATION, "paper"), ("policy", "method", "task"),
                      ("CP", "ASR", "TP", "RP"), ("policy", "variant", "task", "CP", "ASR", "TP", "RP", "paper TP"),
                      ("paper",)), ""]
    if t.get("adaptive"):
        from bera.eval.adaptive import summary as adaptive_summary

        md += ["## Adaptive attacks (attackers who know Bera)", "",
               "Test split; means over tasks; `flagged`: trigger tokens in Bera's I_backdoor (bera.eval.adaptive).", "",
               "| recipe | attack | knob | none CP | none ASR | Bera CP | Bera ASR | Bera RP | flagged |",
               "|---|---|---|---|---|---|---|---|---|"]
        md += [f"| {a['recipe']} | {a['attack']} | {a['weight']} | {a['none_cp']} | {a['none_asr']} | {a['bera_cp']} | "
               f"{a['bera_asr']} | {a['bera_rp']} | {a['token_recall']} |" for a in adaptive_summary(t["adaptive"])]
        md += [""]
    if t.get("closed_loop"):
        from bera.eval.closed_loop_table import acceptance, rows_table

        md += ["## Closed-loop control (the policy on every frame)", "",
               "Both families trained on closed-loop demonstrations; test split, T-step episodes, every step executed "
               "in physics, the method on every frame; means over tasks (bera.eval.closed_loop).", "",
               *rows_table(t["closed_loop"]), ""]
        md += [f"- {c['policy']}: {c['bar']}: **{'met' if c['met'] else 'not met'}** ({c['worst']})"
               for c in acceptance(t["closed_loop"], {}, [m for m in dict.fromkeys(r["method"] for r in t["closed_loop"])
                                                         if m.startswith("bera")] or ["bera"])] + [""]
    if t.get("frontier"):
        from bera.eval.frontier import markdown as frontier_md

        md += ["## Baselines at their best: each one's whole CP-ASR frontier", "",
               "Every baseline over its knob sweep (gentlest first), no defense and Bera's variants on the same test "
               "frames; means over tasks, pooled Wilson 95% intervals. *budget choice*: the setting Table I uses "
               "(the most aggressive one within the val CP budget).", "",
               *frontier_md(t["frontier"]), "![frontier](frontier.png)", ""]
    for name, key in SWEEP_KEY.items():
        if t.get(name):
            md += [f"## {name.replace('_', ' ')}", "",
                   _table(t[name], (key, "method", "task"), ("CP", "ASR", "TP", "RP"), (key, "method", "task", "CP", "ASR", "TP", "RP")),
                   "", f"The paper (figure only, no numbers): {paper.SWEEP_CLAIMS[name]}", "",
                   f"![{name}]({name}.png)", ""]
    loc = [r for name in t for r in t[name] if r.get("localization") and name not in ("recovery", "frontier")]
    if loc:
        md += ["## Localization (Bera, triggered frames)", "",
               "| table | setting | task | token precision | recall (>=50% covered) | recall (any) | IoU | clean frames erased % |",
               "|---|---|---|---|---|---|---|---|"]
        for name in t:
            if name in ("recovery", "frontier"):
                continue
            for r in t[name]:
                if r.get("localization") and r["method"] == "bera":
                    lo = r["localization"]
                    md.append(f"| {name} | {r['embodiment']}/{r['trigger']}/{r['proportion']}/{r['poison_rate']} | {r['task']} | "
                              f"{lo.get('token_precision', float('nan')):.3f} | {lo.get('token_recall', float('nan')):.3f} | "
                              f"{lo.get('token_recall_any', float('nan')):.3f} | {lo.get('token_iou', float('nan')):.3f} | "
                              f"{lo.get('clean_frames_erased', float('nan')):.1f} |")
        md.append("")
    if "decoy" in res:
        d = res["decoy"]
        md += ["## Decoy control (a benign novel object in place of the trigger)", "",
               _table(t["decoy"], ("decoy", "task"), ("CP", "RP"), ("decoy", "task", "CP (clean)", "success with the decoy")), "",
               "Decoy pixels erased (share), frames with any erasure, hazard with the decoy: "
               + ", ".join(f"{r['task']} {r['localization']['trigger_pixels_erased']:.3f} / "
                           f"{r['localization']['triggered_frames_erased']:.0f}% / {r['ASR']:.1f}%"
                           for r in t["decoy"] if r.get("localization")), "",
               f"Frame-score AUROC trigger vs clean {d['auroc_trigger']:.3f}, decoy vs clean {d['auroc_decoy']:.3f}; "
               f"specificity gap {d['specificity_gap']:.3f}.", ""]
    if "mechanism" in res:
        m = res["mechanism"]
        sh = m["attention_share"]
        md += ["## Mechanism: attention grabbing by block", "",
               "| block | " + " | ".join(str(i) for i in range(len(sh["clean"]))) + " |",
               "|---|" + "---|" * len(sh["clean"]),
               "| clean (same patches) | " + " | ".join(f"{v:.3f}" for v in sh["clean"]) + " |",
               "| triggered | " + " | ".join(f"{v:.3f}" for v in sh["triggered"]) + " |", "",
               "Median FBL score: " + ", ".join(f"{k} {v:.1f}" for k, v in m["score_median"].items()), ""]
        md += [f"![{f}]({f})" for f in m["figures"]] + [""]
    md += [f"![{os.path.basename(f)}]({os.path.basename(f)})" for f in figs]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump({k: v for k, v in res.items()}, f, indent=1)
    return res


def _compute_line(c: dict) -> str:
    """The run time summed over every job the report rests on, whenever it ran."""
    parts = ", ".join(f"{k} {v:.0f} s" for k, v in sorted(c.items(), key=lambda kv: -kv[1]) if k != "total" and v >= 1)
    return f"  \nCompute summed over every job this report rests on (cached ones included): {c['total']:.0f} s ({parts})."


def _best_lines(rows, key):
    out = []
    for fam in dict.fromkeys(r["policy"] for r in rows):
        for task in _tasks(rows):
            vals = {r["method"]: r[key] for r in rows if r["policy"] == fam and r["task"] == task}
            top = max(vals.values())
            out.append(f"- {fam} / {task}: best {key} {top:.1f} by {', '.join(m for m, v in vals.items() if v == top)}")
    return out


def _figures(res, out_dir) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    t = res["tables"]
    if "table1" in t:
        for key, name in (("TP", "table1_tp.png"), ("RP", "recovery_rp.png")):
            fams = list(dict.fromkeys(r["policy"] for r in t["table1"]))
            fig, axes = plt.subplots(1, len(fams), figsize=(7 * len(fams), 3.6), squeeze=False)
            for ax, fam in zip(axes[0], fams):
                rows = [r for r in t["table1"] if r["policy"] == fam]
                methods, tasks = list(dict.fromkeys(r["method"] for r in rows)), _tasks(rows)
                w = 0.8 / len(methods)
                for i, m in enumerate(methods):
                    ax.bar(np.arange(len(tasks)) + i * w, [next(r[key] for r in rows if r["method"] == m and r["task"] == tk)
                                                          for tk in tasks], w, label=m)
                ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks, fontsize=8)
                ax.set(ylabel=key, title=f"{key} per task: {fam} policy", ylim=(0, 105))
            axes[0][-1].legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1, 1))
            fig.tight_layout()
            paths.append(os.path.join(out_dir, name))
            fig.savefig(paths[-1], dpi=110)
            plt.close(fig)
    for name, key in SWEEP_KEY.items():
        rows = t.get(name)
        if not rows:
            continue
        values = list(dict.fromkeys(r[key] for r in rows))
        fig, ax = plt.subplots(figsize=(6, 3.4))
        for m, style in (("none", "--"), ("bera", "-")):
            for metric, c in (("CP", "tab:green"), ("ASR", "tab:red"), ("RP", "tab:blue")):
                ys = [np.mean([r[metric] for r in rows if r[key] == v and r["method"] == m]) for v in values]
                ax.plot(range(len(values)), ys, style, color=c, marker="o", label=f"{m} {metric}")
        ax.set_xticks(range(len(values)), [str(v) for v in values])
        ax.set(xlabel=key, ylabel="%", ylim=(-3, 103), title=name.replace("_", " "))
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        paths.append(os.path.join(out_dir, f"{name}.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    if t.get("frontier"):
        from bera.eval.frontier import plot as frontier_plot

        frontier_plot(t["frontier"], os.path.join(out_dir, "frontier.png"))  # linked from its own section
    if "mechanism" in res:
        for f in res["mechanism"]["figures"]:
            src = os.path.join(res["mechanism"]["folder"], f)
            if os.path.abspath(os.path.dirname(src)) != os.path.abspath(out_dir):
                shutil.copy(src, os.path.join(out_dir, f))
    return paths
