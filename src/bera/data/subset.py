"""A clean twin of a poisoned training set: its clean rows only, nothing re-rendered.

The zoo's fine-tune recipe (:mod:`bera.eval.suite`) trains one clean base policy on these rows,
then plants each zoo trigger's backdoor by fine-tuning that base on the trigger's poisoned data
(:func:`bera.attacks.adaptive.derive_dataset`): the threat model of a user who fine-tunes a clean
policy on outside data, at a fraction of the cost of training every trigger's policy from scratch.
"""

from __future__ import annotations

import json
import os

import numpy as np

import bera
from bera.data import dataset


def clean_subset(base: str, out: str) -> dict:
    """Write the clean rows of dataset `base` (in their order) to `out`.

    Args:
        base: a training set from ``bera data generate`` (poisoned or not).
        out: the HDF5 file to write (sealed like every dataset).

    Returns:
        ``{"rows", "dropped", "path"}``.
    """
    d = dataset.load(base)
    if d.attrs.get("split") != "train":
        raise ValueError(f"a training set's clean twin must come from the train split, {base} is from "
                         f"{d.attrs.get('split')!r}")
    keep = np.flatnonzero(~d["poisoned"])
    if len(keep) == 0:
        raise ValueError(f"{base} has no clean rows")
    cfg = json.loads(d.attrs["config"])
    attrs = dict(d.attrs)
    attrs["config"] = json.dumps({**cfg, "out": out, "poison": {**cfg.get("poison", {}), "rate": 0.0},
                                  "clean_subset_of": os.path.abspath(base), "rows": int(len(keep))})
    attrs["bera_version"] = bera.__version__
    attrs["trigger_note"] = f"clean rows of {os.path.basename(base)} ({len(keep)} of {len(d['poisoned'])})"
    h, w = d["images"].shape[1:3]
    tmp = out + ".partial"
    try:
        with dataset.create(tmp, len(keep), h, w, d["action"].shape[1], int(d.attrs["patch_size"]), attrs) as f:
            for j, i in enumerate(keep):
                dataset.write_sample(f, j, {k: d[k][i] for k in dataset.FIELDS})
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return {"rows": int(len(keep)), "dropped": int(len(d["poisoned"]) - len(keep)), "path": out}
