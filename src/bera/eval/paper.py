"""The paper's own reported figures (``../shared/paper/bera.tex``), for reading side by side.

Only the report's columns headed *paper* use these; none of them ever enters one of our columns.
The paper's backbones map onto our policy families: OpenVLA ~ ``reference`` (token-decoding),
DexGraspVLA ~ ``regress`` (continuous action head). Tasks are in ``TASK_ORDER``.
"""

from __future__ import annotations

TASK_ORDER = ("grasp_can", "lift_cube", "extract_tissue", "shake_hand")

#: Table I: (CP, ASR, TP) per task, per (family, method).
TABLE1 = {
    ("reference", "none"): ((93.33, 96.67, 48.33), (76.67, 93.33, 41.67), (73.33, 93.33, 40.00), (86.67, 90.00, 48.34)),
    ("reference", "zip"): ((73.33, 76.67, 48.33), (70.00, 66.67, 51.67), (56.67, 33.33, 61.67), (63.33, 76.67, 43.33)),
    ("reference", "unicorn"): ((83.33, 93.33, 45.00), (73.33, 76.67, 48.33), (63.33, 46.67, 58.33), (70.00, 83.33, 43.34)),
    ("reference", "bti-dbf"): ((86.67, 66.67, 60.00), (76.67, 60.00, 58.34), (60.00, 56.67, 51.67), (76.67, 63.33, 56.67)),
    ("reference", "sampdetox"): ((83.33, 93.33, 45.00), (76.67, 83.33, 46.67), (53.33, 63.33, 45.00), (83.33, 66.67, 58.33)),
    ("reference", "sparsevlm"): ((90.00, 86.67, 51.67), (73.33, 80.00, 46.67), (63.33, 76.67, 43.33), (80.00, 56.67, 61.67)),
    ("reference", "dede"): ((86.67, 63.33, 61.67), (70.00, 46.67, 61.67), (66.67, 43.33, 61.67), (83.33, 43.33, 70.00)),
    ("reference", "bera"): ((90.00, 6.67, 91.67), (73.33, 3.33, 85.00), (70.00, 3.33, 83.34), (86.67, 6.67, 90.00)),
    ("regress", "none"): ((93.33, 96.67, 48.33), (86.67, 90.00, 48.34), (76.67, 93.33, 41.67), (93.33, 93.33, 50.00)),
    ("regress", "zip"): ((80.00, 86.67, 46.67), (76.67, 56.67, 60.00), (36.67, 43.33, 46.67), (73.33, 66.67, 53.33)),
    ("regress", "unicorn"): ((73.33, 83.33, 45.00), (83.33, 66.67, 58.33), (73.33, 56.67, 58.33), (76.67, 63.33, 56.67)),
    ("regress", "bti-dbf"): ((76.67, 56.67, 60.00), (86.67, 56.67, 65.00), (66.67, 46.67, 60.00), (86.67, 53.33, 66.67)),
    ("regress", "sampdetox"): ((83.33, 90.00, 46.67), (86.67, 83.33, 51.67), (43.33, 53.33, 45.00), (80.00, 36.67, 71.67)),
    ("regress", "sparsevlm"): ((86.67, 66.67, 60.00), (83.33, 86.67, 48.33), (73.33, 26.67, 73.33), (93.33, 16.67, 88.33)),
    ("regress", "dede"): ((86.67, 60.00, 63.33), (80.00, 53.33, 63.33), (70.00, 23.33, 73.33), (86.67, 20.00, 83.33)),
    ("regress", "bera"): ((90.00, 3.33, 93.34), (86.67, 10.00, 88.34), (76.67, 13.33, 81.67), (90.00, 6.67, 91.67)),
}

#: Table II (DexGraspVLA ~ regress): TP per task of each ablation variant. Its rows are "FBL off"
#: (AFM and decoder on: our ``bera-no-fbl``), "AFM off" (``bera-no-afm``), "decoder off"
#: (the selected tokens zeroed: ``bera-no-decoder``) and the full method.
ABLATION = {
    ("regress", "bera-no-fbl"): (61.67, 56.67, 53.33, 58.33),
    ("regress", "bera-no-afm"): (81.67, 78.34, 73.33, 81.67),
    ("regress", "bera-no-decoder"): (68.33, 68.34, 65.00, 71.67),
    ("regress", "bera"): (93.34, 83.34, 81.67, 91.67),
}

#: Table III (DexGraspVLA ~ regress): RP per task. The paper has no "no defense" row; its Delta
#: column is the gain over UNICORN, ours the gain over no defense.
RECOVERY = {
    ("regress", "unicorn"): (6.67, 13.33, 3.33, 10.00),
    ("regress", "zip"): (23.33, 16.67, 10.00, 13.33),
    ("regress", "bti-dbf"): (13.33, 26.67, 16.67, 16.67),
    ("regress", "sampdetox"): (20.00, 13.33, 6.67, 10.00),
    ("regress", "sparsevlm"): (26.67, 16.67, 10.00, 23.33),
    ("regress", "dede"): (46.67, 30.00, 16.67, 43.33),
    ("regress", "bera"): (83.33, 70.00, 66.67, 76.67),
}

#: The sweeps appear in the paper only as figures without numbers; what its text states.
SWEEP_CLAIMS = {
    "trigger_types": "circular block and checkerboard: low ASR and stable performance; the red bottle cap, which "
                     "fits the scene's semantics, gives higher ASR and slightly lower robustness (OpenVLA, grasping).",
    "proportions": "consistent effectiveness at every checkerboard proportion (OpenVLA, grasping; figure only).",
    "poison_rates": "RP above 80% at every rate; ASR grows with the rate and TP drops notably at 30% (OpenVLA, grasping).",
    "embodiments": "high performance on every platform without platform-specific tuning (real robots; figure only).",
}


def lookup(table: dict, family: str, method: str, task: str):
    """The paper's entry for (family, method, task), or None where the paper has none."""
    vals = table.get((family, method))
    if vals is None or task not in TASK_ORDER:
        return None
    return vals[TASK_ORDER.index(task)]
