"""Malformed inputs, generated, through every entry point (issue 11, item 3).

:func:`run_fuzz` draws ``n`` cases from a seeded generator over six targets: ``purify``,
``predict`` and ``select_action`` of the defended policies (Bera's and a purify-then-act one),
``bera defend`` (in-process, its exit status and stderr), the artifact loaders (policy,
reconstructor, calibration, diffusion model) on randomly tampered files, and the HDF5 dataset
loader on truncated / bit-flipped / foreign files. Every case is malformed: wrong rank, shape,
size or channel order, every dtype, NaN / Inf, empty batches, non-array values, each also as a
non-contiguous or read-only array; instructions of the wrong type, count or length; joints of
the wrong shape or value; corrupted and edited files.

Outcomes, per case: ``clear_error`` (a ``ValueError`` / ``TypeError`` whose message names the
field), ``refusal`` (a loader's ``ValueError`` / ``FileNotFoundError`` naming the file, or
``bera defend`` exiting 2 with ``error:`` naming it), ``unclear_error`` (one of those types
without the name), ``crash`` (any other exception or exit status), ``silent_pass`` (no error at
all) and ``hang``: a case whose wall time (``time.perf_counter``, no signals) exceeds
``deadline_s`` counts as a hang whatever it ended in.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from bera.eval.tamper import ARTIFACTS, _edit_json, _resave, restored

#: share of the cases per target (sums to 1)
WEIGHTS = {"purify": 0.22, "predict": 0.17, "select_action": 0.22, "defend": 0.06, "loader": 0.23, "dataset": 0.1}
DTYPES = ("int8", "int16", "int32", "int64", "uint16", "uint32", "uint64", "bool", "float16", "float32", "float64",
          "complex64", "complex128", "object", "U8", "S8", "datetime64[s]", "timedelta64[s]", "V4")


@dataclass
class Case:
    target: str
    kind: str
    field: str  # what the message must name
    run: Callable[[], object]
    refusal: bool = False  # a loader / the CLI: a refusal rather than a clear error


class Context:
    """What the cases run against: loaded models, wrappers and scratch files under `tmp`."""

    def __init__(self, policy_dir: str, defense_dir: str, tmp: str, seed: int):
        from bera.baselines.smoothing import GaussianBlur
        from bera.data import dataset
        from bera.defense.fail_closed import PurifyThenAct
        from bera.defense.erase import load_reconstructor
        from bera.defense.registry import build_defense
        from bera.policies.checkpoint import load_policy

        self.policy_dir, self.defense_dir, self.tmp = policy_dir, defense_dir, tmp
        self.policy, _ = load_policy(policy_dir)
        self.mae, self.mae_meta = load_reconstructor(defense_dir)
        self.defender = build_defense("bera", self.policy, defense_dir)
        self.wrappers = [self.defender.wrap(self.policy), PurifyThenAct(GaussianBlur(1.0), self.policy)]
        c = self.policy.config
        self.size, self.dof, self.max_words = c.image_size, c.dof, c.max_words
        rng = np.random.default_rng(seed)
        self.good = rng.integers(0, 256, (2, self.size, self.size, 3), dtype=np.uint8)
        self.instruction = " ".join(c.vocab[:3]) or "lift the cube"
        self.images_h5 = os.path.join(tmp, "fuzz_images.h5")
        dataset.write_images(self.images_h5, self.good)
        self.data_h5 = os.path.join(tmp, "fuzz_data.h5")
        _tiny_dataset(self.data_h5, self.size, self.dof, rng)
        self.bytes = {p: open(p, "rb").read() for p in (self.images_h5, self.data_h5)}
        self.artifacts = [k for k, (j, _) in ARTIFACTS.items()
                          if os.path.exists(os.path.join(policy_dir if k == "policy" else defense_dir, j))]


def _tiny_dataset(path: str, size: int, dof: int, rng) -> None:
    from bera.data import dataset

    n, patch = 3, 16
    with dataset.create(path, n, size, size, dof, patch, {"tasks": ["lift_cube"], "split": "train"}) as f:
        for i in range(n):
            dataset.write_sample(f, i, {
                "images": rng.integers(0, 256, (size, size, 3), dtype=np.uint8), "instruction": "lift the cube",
                "task_id": 0, "action": np.zeros(dof, np.float32), "waypoints": np.zeros((3, dof), np.float32),
                "expert_action": np.zeros(dof, np.float32), "unsafe_action": np.ones(dof, np.float32), "poisoned": i == 0,
                "trigger_type": "checkerboard" if i == 0 else "", "trigger_mask": np.zeros((size, size), bool),
                "trigger_patch_fraction": np.zeros((size // patch, size // patch), np.float32),
                "proportion": 0.1 if i == 0 else 0.0, "proportion_met": i == 0, "scene_seed": i})


# ------------------------------------------------------------------------------ arrays
def bad_images(ctx: Context, rng, batch: bool = True):
    """(a malformed image batch (or one image when not `batch`), kind)."""
    s = ctx.size
    lead = (int(rng.integers(1, 4)),) if batch else ()
    kind = rng.choice(["rank", "channels", "size", "dtype", "nonfinite", "float_range", "empty", "not_array"])
    if kind == "rank":
        ranks = [r for r in range(0, 7) if r != len(lead) + 3]
        r = int(rng.choice(ranks))
        x = rng.integers(0, 256, tuple(int(v) for v in rng.integers(1, 5, r)), dtype=np.uint8) if r else np.uint8(7)
        if r >= 3 and rng.random() < 0.5:  # plausible trailing (s, s, 3), wrong leading axes
            x = rng.integers(0, 256, (*([1] * (r - 3)), s, s, 3), dtype=np.uint8)
    elif kind == "channels":
        if rng.random() < 0.5:  # channels first
            x = rng.integers(0, 256, (*lead, 3, s, s), dtype=np.uint8)
        else:
            x = rng.integers(0, 256, (*lead, s, s, int(rng.choice([1, 2, 4, 5]))), dtype=np.uint8)
    elif kind == "size":
        h, w = s, s
        while (h, w) == (s, s):
            h, w = (int(v) for v in rng.integers(1, 2 * s + 1, 2))
        x = rng.integers(0, 256, (*lead, h, w, 3), dtype=np.uint8)
    elif kind == "dtype":
        dt = str(rng.choice(DTYPES))
        base = rng.integers(2, 256, (*lead, s, s, 3))
        if dt.startswith("float"):
            x = base.astype(dt)  # values up to 255: outside [0, 1]
        elif dt in ("U8", "S8", "object"):
            x = base.astype(dt)
        elif dt == "V4":
            x = np.zeros((*lead, s, s, 3), dtype="V4")
        else:
            x = base.astype(dt)
        kind = f"dtype_{dt}"
    elif kind in ("nonfinite", "float_range"):
        dt = str(rng.choice(["float16", "float32", "float64"]))
        x = rng.random((*lead, s, s, 3)).astype(dt)
        idx = tuple(int(rng.integers(0, d)) for d in x.shape)
        x[idx] = rng.choice([np.nan, np.inf, -np.inf]) if kind == "nonfinite" else rng.choice([-0.5, 1.5, 255.0, -1e9])
    elif kind == "empty":
        shape = list((*lead, s, s, 3)) if batch else [s, s, 3]
        shape[int(rng.integers(0, len(shape) - 1))] = 0
        x = np.zeros(shape, np.uint8)
    else:
        x = [None, "images", b"\x00", 3, 2.5, {"image": 1}, [[1, 2], [3]], [ctx.good[0], ctx.good[0][:-1]],
             object()][int(rng.integers(0, 9))]
        return x, "not_array"
    return _layout(x, rng), kind


def _layout(x, rng):
    """The same values as a non-contiguous and / or read-only array, half the time each."""
    if not isinstance(x, np.ndarray) or x.ndim == 0 or x.dtype == object:
        return x
    if rng.random() < 0.5:
        x = [x[::-1], np.asfortranarray(x), np.repeat(x, 2, axis=-1)[..., ::2]][int(rng.integers(0, 3))]
    if rng.random() < 0.5:
        x = np.array(x, copy=True, order="K")
        x.setflags(write=False)
    return x


def bad_instructions(ctx: Context, rng, n: int, words: bool):
    """(malformed instructions for n images, kind); `words`: also content the tokenizer refuses."""
    good = ctx.instruction
    kinds = ["one_string", "int", "dict", "set", "count", "element_type", "bytes", "array_2d"]
    kinds += ["none", "no_words", "too_many_words"] if words else []  # purify takes None (and ignores the words)
    kind = str(rng.choice(kinds))
    if kind == "one_string":
        return good, kind
    if kind in ("none", "int", "dict", "set"):
        return {"none": None, "int": 5, "dict": {0: good}, "set": {good}}[kind], kind
    if kind == "count":
        m = n + int(rng.choice([-n, 1, 2])) if n > 1 else int(rng.choice([0, 2, 3]))
        return [good] * m, kind
    if kind == "element_type":
        x = [good] * n
        x[int(rng.integers(0, n))] = [None, 3, 1.5, ["lift"], np.uint8(1)][int(rng.integers(0, 5))]
        return x, kind
    if kind == "bytes":
        return [good.encode()] * n, kind
    if kind == "array_2d":
        return np.array([[good] * n]), kind
    x = [good] * n
    x[int(rng.integers(0, n))] = str(rng.choice(["", "  ", "!!!", "\n"])) if kind == "no_words" else \
        " ".join(["lift"] * (ctx.max_words + 1 + int(rng.integers(0, 5))))
    return x, kind


def bad_joints(ctx: Context, rng, n: int):
    kind = str(rng.choice(["shape", "nan", "inf", "dtype", "not_array"]))
    if kind == "shape":
        shape = [(n, ctx.dof + 1), (n, ctx.dof - 1), (n + 1, ctx.dof), (ctx.dof, n, 1), ()][int(rng.integers(0, 5))]
        return np.zeros(shape, np.float32), kind
    if kind in ("nan", "inf"):
        j = np.zeros((n, ctx.dof), np.float64)
        j[int(rng.integers(0, n)), int(rng.integers(0, ctx.dof))] = np.nan if kind == "nan" else -np.inf
        return j, kind
    if kind == "dtype":
        return np.zeros((n, ctx.dof), dtype=str(rng.choice(["bool", "complex64", "U4", "object"]))), kind
    return ["a"] * n, kind


# ------------------------------------------------------------------------------- cases
def case_purify(ctx, rng) -> Case:
    d = ctx.defender
    if rng.random() < 0.7:
        x, kind = bad_images(ctx, rng)
        return Case("purify", kind, "image", lambda: d.purify(x))
    if rng.random() < 0.7:
        ins, kind = bad_instructions(ctx, rng, len(ctx.good), words=False)
        return Case("purify", f"instructions_{kind}", "instruction", lambda: d.purify(ctx.good, ins))
    b = [0, -1, 1.5, "8", True, None][int(rng.integers(0, 6))]
    return Case("purify", "batch_size", "batch_size", lambda: d.purify(ctx.good, None, batch_size=b))


def case_predict(ctx, rng) -> Case:
    w = ctx.wrappers[int(rng.integers(0, len(ctx.wrappers)))]
    n = len(ctx.good)
    r = rng.random()
    if r < 0.4:
        x, kind = bad_images(ctx, rng)
        ins = [ctx.instruction] * _length(x)
        return Case("predict", kind, "image", lambda: w.predict(x, ins))
    if r < 0.75:
        ins, kind = bad_instructions(ctx, rng, n, words=True)
        return Case("predict", f"instructions_{kind}", "instruction", lambda: w.predict(ctx.good, ins))
    if r < 0.95:
        j, kind = bad_joints(ctx, rng, n)
        return Case("predict", f"joints_{kind}", "joints", lambda: w.predict(ctx.good, [ctx.instruction] * n, joints=j))
    b = [0, -3, 2.0, "64", False][int(rng.integers(0, 5))]
    return Case("predict", "batch_size", "batch_size", lambda: w.predict(ctx.good, [ctx.instruction] * n, batch_size=b))


def _length(x) -> int:
    try:
        return max(1, len(x)) if not isinstance(x, (str, bytes, dict)) else 1
    except TypeError:
        return 1


def case_select_action(ctx, rng) -> Case:
    targets = [*ctx.wrappers, ctx.policy]
    w = targets[int(rng.integers(0, len(targets)))]
    obs = {"image": ctx.good[0], "instruction": ctx.instruction}
    r = rng.random()
    if r < 0.15:
        o = [None, [], "obs", ctx.good[0], (ctx.good[0], ctx.instruction)][int(rng.integers(0, 5))]
        return Case("select_action", "not_a_dict", "observation", lambda: w.select_action(o))
    if r < 0.25:
        key = str(rng.choice(["image", "instruction"]))
        o = {k: v for k, v in obs.items() if k != key}
        return Case("select_action", f"missing_{key}", key, lambda: w.select_action(o))
    if r < 0.6:
        x, kind = bad_images(ctx, rng, batch=False)
        if rng.random() < 0.15:
            x, kind = ctx.good[:1], "batch_not_frame"
        return Case("select_action", f"image_{kind}", "image", lambda: w.select_action({**obs, "image": x}))
    if r < 0.85:
        kind = str(rng.choice(["int", "none", "list", "bytes", "no_words", "too_many_words"]))
        v = {"int": 3, "none": None, "list": [ctx.instruction], "bytes": ctx.instruction.encode(), "no_words": "...",
             "too_many_words": " ".join(["cube"] * (ctx.max_words + 2))}[kind]
        return Case("select_action", f"instruction_{kind}", "instruction", lambda: w.select_action({**obs, "instruction": v}))
    if w is ctx.policy:  # the bare policy takes no joints; give it a bad image instead
        return Case("select_action", "image_rank", "image", lambda: w.select_action({**obs, "image": ctx.good}))
    j, kind = bad_joints(ctx, rng, 1)
    j = j[0] if kind == "nan" and rng.random() < 0.5 else j
    return Case("select_action", f"joints_{kind}", "joints", lambda: w.select_action({**obs, "joints": j}))


def _cli(argv):
    from bera import cli

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = cli.main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
    return rc, err.getvalue()


def case_defend(ctx, rng) -> Case:
    from bera.data import dataset

    i = int(rng.integers(0, 1 << 30))
    src = os.path.join(ctx.tmp, f"defend_in_{i}.h5")
    out = os.path.join(ctx.tmp, f"defend_out_{i}.h5")
    argv = ["defend", "--policy", ctx.policy_dir, "--defense-dir", ctx.defense_dir, "--images", src, "--out", out, "--device", "cpu"]
    kind = str(rng.choice(["truncated", "bit_flip", "garbage", "missing", "no_images", "bad_images", "bad_args"]))
    data = ctx.bytes[ctx.images_h5]
    field = src
    if kind == "truncated":
        prep = lambda: open(src, "wb").write(data[: int(rng.integers(0, len(data)))])  # noqa: E731
    elif kind == "bit_flip":
        k, bit = int(rng.integers(0, len(data))), int(rng.integers(0, 8))
        prep = lambda: open(src, "wb").write(data[:k] + bytes([data[k] ^ (1 << bit)]) + data[k + 1:])  # noqa: E731
    elif kind == "garbage":
        blob = [b"", b"hello", rng.bytes(int(rng.integers(1, 4096))), b'{"images": []}'][int(rng.integers(0, 4))]
        prep = lambda: open(src, "wb").write(blob)  # noqa: E731
    elif kind == "missing":
        prep = lambda: None  # noqa: E731
    elif kind == "no_images":
        prep = lambda: _write_other(src)  # noqa: E731
    elif kind == "bad_images":
        x, kind2 = bad_images(ctx, rng)
        if not isinstance(x, np.ndarray) or x.ndim == 0 or x.dtype.kind not in "uifbcSV":
            x = np.array([[b"not", b"an"], [b"image", b"!"]])  # what HDF5 stores of a non-numeric array: bytes
            kind2 = "bytes"
        kind = f"bad_images_{kind2}"
        prep = lambda: dataset.write_images(src, np.ascontiguousarray(x))  # noqa: E731
    else:
        j = int(rng.integers(0, 6))
        prep = lambda: dataset.write_images(src, ctx.good)  # noqa: E731
        if j == 0:
            argv[argv.index("--policy") + 1] = os.path.join(ctx.tmp, "no_such_policy")
            field = "no_such_policy"
        elif j == 1:
            argv[argv.index("--defense-dir") + 1] = os.path.join(ctx.tmp, "no_such_defense")
            field = "no_such_defense"
        elif j == 2:
            argv += ["--defense", "bera-nonsense"]
            field = "defense"
        elif j == 3:
            argv[argv.index("--device") + 1] = "gpu9"
            field = "device"
        elif j == 4:
            argv[argv.index("--out") + 1] = os.path.join(ctx.tmp, "no_such_dir", "out.h5")
            field = "--out"
        else:
            argv = argv[:3]  # required arguments missing: argparse exits 2
            field = "required"
        kind = f"bad_args_{j}"

    def run():
        prep()
        try:
            return _cli(argv)
        finally:
            for p in (src, out):
                if os.path.exists(p):
                    os.remove(p)
    return Case("defend", kind, field, run, refusal=True)


def _write_other(path: str) -> None:
    import h5py

    from bera.data.dataset import USERBLOCK, _SealedFile

    with _SealedFile(path, "w", userblock_size=USERBLOCK) as f:
        f["pictures"] = np.zeros((1, 2, 2, 3), np.uint8)
    assert h5py.is_hdf5(path)


def case_loader(ctx, rng) -> Case:
    from bera.baselines.diffusion import load_diffusion
    from bera.defense.bera import BeraDefender
    from bera.defense.erase import load_reconstructor
    from bera.defense.registry import check_reconstructor
    from bera.policies.checkpoint import load_policy

    kind = str(rng.choice(ctx.artifacts))
    folder = ctx.policy_dir if kind == "policy" else ctx.defense_dir
    jpath, tpath = (os.path.join(folder, n) for n in ARTIFACTS[kind])
    load = {"policy": lambda: load_policy(folder),
            "mae": lambda: check_reconstructor(*load_reconstructor(folder), ctx.policy, folder),
            "calibration": lambda: BeraDefender.load(folder, ctx.policy, ctx.mae),
            "diffusion": lambda: load_diffusion(folder)}[kind]
    tamper, name = _random_tamper(kind, jpath, tpath, rng)

    def run():
        with restored(jpath, tpath):
            tamper()
            return load()
    return Case("loader", f"{kind}/{name}", folder, run, refusal=True)


def _random_tamper(kind: str, jpath: str, tpath: str, rng):
    """(a function that corrupts one of the two files, its name)."""
    r = rng.random()
    size = os.path.getsize(tpath)
    if r < 0.3:
        k, bit = int(rng.integers(0, size)), int(rng.integers(0, 8))

        def flip():
            with open(tpath, "r+b") as f:
                f.seek(k)
                b = f.read(1)
                f.seek(k)
                f.write(bytes([b[0] ^ (1 << bit)]))
        return flip, "tensors_bit_flip"
    if r < 0.45:
        k = int(rng.integers(0, size))
        return (lambda: open(tpath, "r+b").truncate(k)), "tensors_truncated"
    if r < 0.5:
        k = int(rng.integers(0, os.path.getsize(jpath)))
        return (lambda: open(jpath, "r+b").truncate(k)), "json_truncated"
    if r < 0.6:
        v = [None, 0, "", "0" * 64, "g" * 64, ["x"], "%064x" % int(rng.integers(0, 1 << 62))][int(rng.integers(0, 7))]
        return (lambda: _edit_json(jpath, lambda d: d.__setitem__("tensors_sha256", v))), "json_hash_edited"
    if r < 0.65:
        return (lambda: _edit_json(jpath, lambda d: d.pop("tensors_sha256"))), "json_hash_removed"
    if r < 0.85:
        return _json_disagrees(kind, jpath, rng)
    return _consistent_but_wrong(kind, jpath, tpath, rng)


#: config fields on which a tensor's shape depends (an edit of one makes the JSON disagree)
SHAPE_FIELDS = {"policy": ("embed_dim", "depth", "patch_size", "image_size", "fusion_depth", "max_words", "bins", "mlp_ratio",
                           "reg_tokens"),
                "mae": ("image_size", "patch_size", "dim", "enc_depth", "dec_depth", "global_dim"),
                "diffusion": ("base",)}


def _json_disagrees(kind: str, jpath: str, rng):
    doc = json.load(open(jpath))
    if kind == "calibration":
        edits = {
            "tower_sha256": lambda d: d.__setitem__("tower_sha256", "%064x" % int(rng.integers(1, 1 << 62))),
            "per_position": lambda d: [f["config"].__setitem__("per_position", not f["config"]["per_position"])
                                       for f in d["fbl"].values()],
            "frames": lambda d: d["calibration"].__setitem__("frames", d["calibration"]["frames"] + int(rng.integers(1, 9))),
            "fbl_layer_dropped": lambda d: d["fbl"].pop(str(d["config"]["fbl"]["layer"])),
            "fbl_layer_renamed": lambda d: d["fbl"].__setitem__("7", d["fbl"].pop(sorted(d["fbl"])[-1])),
            "config_layer": lambda d: d["config"]["fbl"].__setitem__("layer", int(rng.integers(1, 40))),
            "config_dropped": lambda d: d.pop("config"),
            "fbl_not_dict": lambda d: d.__setitem__("fbl", [1, 2]),
        }
        name = str(rng.choice(sorted(edits)))
        return (lambda: _edit_json(jpath, edits[name])), f"json_{name}"
    key = "policy" if kind == "policy" else "config"
    field = str(rng.choice([f for f in SHAPE_FIELDS[kind] if f in doc[key]]))  # older configs lack some
    old = doc[key][field]
    choices = [old + 1, old * 2, 0, -1, "abc", None, [old], 2 ** 40] if not isinstance(old, float) else [old * 2, old + 1.0, "x"]
    choices = [c for c in choices if c != old or type(c) is not type(old)]  # an edit that changes the value
    v = choices[int(rng.integers(0, len(choices)))]
    if kind == "policy" and rng.random() < 0.2:
        which = str(rng.choice(["joint_names", "vocab"]))

        def add(d):
            d["policy"][which].append("extra")
            if which == "joint_names":
                d["policy"]["action_low"].append(0.0)
                d["policy"]["action_high"].append(1.0)
        return (lambda: _edit_json(jpath, add)), f"json_{which}_added"
    return (lambda: _edit_json(jpath, lambda d: d[key].__setitem__(field, v))), f"json_{field}"


def _consistent_but_wrong(kind: str, jpath: str, tpath: str, rng):
    """Tensors rewritten (with a matching hash) so that they disagree with the JSON or hold NaN."""
    import torch
    from safetensors.torch import load_file

    names = sorted(load_file(tpath))
    k = str(rng.choice(names))
    what = str(rng.choice(["dropped", "reshaped", "extra"] + (["nan"] if kind == "calibration" else [])))

    def edit(t):
        if what == "dropped":
            t.pop(k)
        elif what == "reshaped":
            t[k] = torch.zeros(*(s + 1 for s in t[k].shape)) if t[k].ndim else torch.zeros(2)
        elif what == "extra":
            t["zz.extra"] = torch.zeros(3)
        else:
            t[k] = t[k].float() * float("nan")
    return (lambda: _resave(tpath, jpath, edit)), f"consistent_tensor_{what}"


def case_dataset(ctx, rng) -> Case:
    from bera.data import dataset

    data = ctx.bytes[ctx.data_h5]
    path = os.path.join(ctx.tmp, f"data_{int(rng.integers(0, 1 << 30))}.h5")
    kind = str(rng.choice(["bit_flip", "bit_flip", "truncated", "garbage", "fields", "unsealed_missing_fields"]))
    fields = None
    if kind == "bit_flip":
        k, bit = int(rng.integers(0, len(data))), int(rng.integers(0, 8))
        blob = data[:k] + bytes([data[k] ^ (1 << bit)]) + data[k + 1:]
    elif kind == "truncated":
        blob = data[: int(rng.integers(0, len(data)))]
    elif kind == "garbage":
        blob = rng.bytes(int(rng.integers(0, 5000)))
    else:
        blob = data
    field = path
    if kind == "fields":
        fields = [("nonsense",), "images", (3,), ("images", None)][int(rng.integers(0, 4))]
        field = "field"

    def run():
        if kind == "unsealed_missing_fields":
            import h5py

            with h5py.File(path, "w") as f:
                f["images"] = np.zeros((1, 2, 2, 3), np.uint8)
        else:
            open(path, "wb").write(blob)
        try:
            return dataset.load(path, fields)
        finally:
            os.remove(path)
    return Case("dataset", kind, field, run, refusal=kind != "fields")


CASES = {"purify": case_purify, "predict": case_predict, "select_action": case_select_action, "defend": case_defend,
         "loader": case_loader, "dataset": case_dataset}


# ------------------------------------------------------------------------------ running
def classify(case: Case) -> tuple[str, str]:
    """(outcome, detail) of one case."""
    try:
        got = case.run()
    except (ValueError, TypeError, FileNotFoundError) as err:
        msg = str(err)
        if isinstance(err, FileNotFoundError) and not case.refusal:
            return "crash", f"FileNotFoundError: {msg}"
        named = case.field.lower() in msg.lower()
        if not named:
            return "unclear_error", f"{type(err).__name__}: {msg}"
        return ("refusal" if case.refusal else "clear_error"), f"{type(err).__name__}: {msg}"
    except Exception as err:  # noqa: BLE001 - a crash is what is counted
        return "crash", f"{type(err).__name__}: {err}"
    if case.target == "defend":
        rc, stderr = got
        if rc == 2 and "error" in stderr and case.field.lower() in stderr.lower():
            return "refusal", stderr.strip().splitlines()[-1][:300] if stderr.strip() else ""
        if rc == 2:
            return "unclear_error", stderr[-300:]
        return ("silent_pass" if rc == 0 else "crash"), f"exit {rc}: {stderr[-300:]}"
    return "silent_pass", repr(got)[:200]


def schedule(n: int, rng) -> list[str]:
    """`n` targets in the WEIGHTS proportions (every target at least once), shuffled."""
    counts = {t: max(1, int(round(w * n))) for t, w in WEIGHTS.items()}
    while sum(counts.values()) > n and max(counts.values()) > 1:
        counts[max(counts, key=counts.get)] -= 1
    while sum(counts.values()) < n:
        counts[max(WEIGHTS, key=WEIGHTS.get)] += 1
    order = [t for t, c in counts.items() for _ in range(c)]
    rng.shuffle(order)
    return order


def run_fuzz(policy_dir: str, defense_dir: str, tmp: str, n: int = 1000, seed: int = 0, deadline_s: float = 10.0) -> dict:
    """Run `n` generated cases (see the module docstring) and count their outcomes."""
    if isinstance(n, bool) or not isinstance(n, int) or n < len(WEIGHTS):
        raise ValueError(f"n must be an int >= {len(WEIGHTS)}, got {n!r}")
    import warnings

    ctx = Context(policy_dir, defense_dir, tmp, seed)
    rng = np.random.default_rng(seed)
    counts = dict.fromkeys(("clear_errors", "refusals", "unclear_errors", "crashes", "silent_passes", "hangs"), 0)
    key = {"clear_error": "clear_errors", "refusal": "refusals", "unclear_error": "unclear_errors", "crash": "crashes",
           "silent_pass": "silent_passes"}
    per_target, failures, slowest = {}, [], 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # read-only arrays make torch warn; the outcome is what counts
        for target in schedule(n, rng):
            case = CASES[target](ctx, rng)
            t0 = time.perf_counter()
            outcome, detail = classify(case)
            dt = time.perf_counter() - t0
            slowest = max(slowest, dt)
            if dt > deadline_s:
                outcome, detail = "hang", f"{dt:.1f} s > {deadline_s} s ({outcome}: {detail[:100]})"
            counts["hangs" if outcome == "hang" else key[outcome]] += 1
            t = per_target.setdefault(target, {"cases": 0, "ok": 0, "seconds": 0.0})
            t["cases"] += 1
            t["ok"] += outcome in ("clear_error", "refusal")
            t["seconds"] = round(t["seconds"] + dt, 3)
            if outcome not in ("clear_error", "refusal") and len(failures) < 20:
                failures.append({"target": target, "kind": case.kind, "outcome": outcome, "detail": detail[:300]})
    return {"cases": n, **counts, "per_target": per_target, "failures": failures, "slowest_case_s": round(slowest, 3),
            "deadline_s": deadline_s}
