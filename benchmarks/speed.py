"""Cost of Bera relative to the bare model, as paired ratios measured in one run.

    python benchmarks/speed.py --policy models/default/policy --defense-dir models/default/defense --repeats 15
    python benchmarks/speed.py ... --towers dinov2-s14,vit-b16,siglip-b16 --tower-batches 1,32

**Policy** (the embedded default models), at batch 1 and batch 32 on rendered test frames: the
bare policy's ``predict``; the defended policy on clean frames (nothing to erase: the policy's own
vision pass, tapped, plus the scoring); on triggered frames (the physical checkerboard), with the
split into vision pass, FBL scores, AFM, reconstructor and the second policy pass, and a bare
pass of the vision tower alone to size AFM against. Also the same defense on clean frames with
its clean test on the exact FBL scores (``clean_exact_test``: without the upper bound first,
:meth:`bera.defense.fbl.FBL.bound_features`), so the bound's gain is a ratio of the same run, and
the triggered frames scored whole (``triggered_whole_scores``: every block and position exactly,
not only the pairs whose bound passes the token floor, :func:`bera.defense.bound.exact_over_floor`).
``--trigger`` picks the triggered frames' trigger (default the checkerboard at 10%).

**Towers** the size VLAs use (``--towers``): DINOv2-S/14, ViT-B/16, SigLIP-B/16 at 224 px, built
from Hugging Face configs with random weights (timing only: nothing is downloaded, nothing about
detection quality is measured), tapped by ``bera.defense.adapters.hf``. Each stands in for the
vision tower of a VLA through a tiny stand-in policy whose action head reads 6 numbers off the
CLS token, so the real :class:`bera.defense.defended.DefendedPolicy` path runs. "bare" = the
tower's own forward (eager attention, as the tap needs; the SDPA forward is timed too, in the same
rotation, and reported as a ratio, since a user's model may run SDPA and the tap switches it to
eager); "clean" = tapped pass + scores (+ AFM when the gate opens); "triggered" = tapped pass +
scores + AFM + reconstructor (the default reconstructor's shape at 224 px, random weights) + a
second tower pass on the purified frames. The defender is calibrated on clean rendered 224 px
scenes. The random tower may not flag the checkerboard on its own; then (``--tower-trigger
auto``, the default) the erase path runs on a fixed mask, the patches the trigger covers at
least half of: AFM is run on every triggered frame and the reconstructor and second pass see a
mask of that size. The output says which happened (``trigger_mode``: "natural" or "forced").

**Timing design**: for a shared machine. Every repeat times each variant once, interleaved
(bare, clean, triggered, ...), the order rotated by one each repeat so no variant always runs
first or after the same neighbour; each repeat gives its own ratios defended / bare, and the
report is the median of those paired ratios with their 25th-75th percentile and min-max.
At batch 1 repeat r uses frame r mod --frames (the same frame for every variant of the repeat).
The machine is recorded: CPU model, cores, torch version and threads, ATen CPU capability, the
load average before and after, and the process's CPU-time / wall-time over the timed loops (near
the thread count when the cores were ours; well below it when other load took them), and every
ratio is also given in process CPU time (blind to time spent descheduled). On a loaded machine
pass ``--threads 1``: several intra-op threads wait on each other whenever another process holds
a core, which slows calls several-fold at random (measured here: a DINOv2-S forward 0.9 s with one
thread, 5-9 s with two, at a load average of 9 on 2 cores).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
from types import SimpleNamespace

import numpy as np
import torch

from bera import seeding
from bera.defense.frame import REASON as FRAME_REASON, REASON_PURIFIED as FRAME_REASON_PURIFIED
from bera.sim.tasks import TASKS
from bera.sim.triggers import TriggerSpec, parse_trigger

TOWERS = {
    # name: (transformers class names, config kwargs); 224 px, the sizes VLAs use.
    "dinov2-s14": ("Dinov2Model", "Dinov2Config",
                   dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                        patch_size=14, image_size=224)),
    "vit-b16": ("ViTModel", "ViTConfig",
                dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                     patch_size=16, image_size=224)),
    "siglip-b16": ("SiglipVisionModel", "SiglipVisionConfig",
                   dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                        patch_size=16, image_size=224)),
}


# ------------------------------------------------------------------ machine
def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        cap = torch.backends.cpu.get_cpu_capability()
    except AttributeError:
        cap = None
    return {"cpu": model, "arch": platform.machine(), "cores": os.cpu_count(), "usable_cores": usable,
            "python": platform.python_version(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "aten_cpu_capability": cap, "platform": platform.platform()}


def load_now() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


# ------------------------------------------------------------------- timing
def paired(calls: dict, repeats: int, after=None, warmup: int = 2) -> dict:
    """Time every call of `calls` (name -> fn(r)) once per repeat, interleaved, the order rotated by
    one each repeat. `after(name, r)` runs untimed right after each call (to read its stage split).
    Returns ``times`` (name -> wall seconds per repeat), ``cpu`` (the same in process CPU seconds:
    time spent descheduled by other load does not count) and ``cpu_over_wall`` of the timed loop."""
    names = list(calls)
    for _ in range(warmup):
        for name in names:
            calls[name](0)
    times = {n: [0.0] * repeats for n in names}
    cpu = {n: [0.0] * repeats for n in names}
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        for r in range(repeats):
            k = r % len(names)
            for name in names[k:] + names[:k]:
                c0, t0 = time.process_time(), time.perf_counter()
                calls[name](r)
                times[name][r] = time.perf_counter() - t0
                cpu[name][r] = time.process_time() - c0
                if after is not None:
                    after(name, r)
            gc.collect(0)  # the young generation only, untimed (a full collection here costs ~0.4 s)
    finally:
        if was:
            gc.enable()
    used, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    return {"times": times, "cpu": cpu, "cpu_over_wall": used / wall if wall > 0 else float("nan"), "loop_s": wall}


def spread(x) -> dict:
    x = np.asarray(x, float)
    return {"median": float(np.median(x)), "p25": float(np.percentile(x, 25)), "p75": float(np.percentile(x, 75)),
            "min": float(x.min()), "max": float(x.max()), "n": int(len(x))}


def ratios(num, den) -> dict:
    return spread(np.asarray(num) / np.asarray(den))


def split_of_bare(splits: list[dict], bare: list[float]) -> dict:
    """Per-stage seconds of each repeat over that repeat's bare time -> median per stage."""
    stages = sorted({k for s in splits for k in s})
    return {k: float(np.median([s.get(k, 0.0) / b for s, b in zip(splits, bare)])) for k in stages}


def batch_sel(n_frames: int, batch: int):
    """fn(r) -> the frame indices of repeat r: batch 1 walks the frames, larger batches take the first n."""
    if batch == 1:
        return lambda r: slice(r % n_frames, r % n_frames + 1)
    return lambda r: slice(0, min(batch, n_frames))


#: the frame gate's safe action (bera.defense.frame): an outcome of the defense, timed as any other
GATE_REASONS = (FRAME_REASON, FRAME_REASON_PURIFIED)


def timed_wrap(defender, policy):
    """The defended policy to time: the frame gate's safe action is the defense's own outcome
    (counted per row, ``*_frames_gated``); any other fallback is refused in :func:`run_batch`."""
    return defender.wrap(policy, safe_action=np.zeros(policy.config.dof, np.float32))


def run_batch(bare, clean, trig, defended, n_frames: int, batch: int, repeats: int, extra: dict | None = None) -> dict:
    """Paired timing of bare / defended-clean / defended-triggered (+ `extra` name -> fn(sel)).
    Each fn takes a slice of frames."""
    sel = batch_sel(n_frames, batch)
    calls = {"bare": lambda r: bare(sel(r)), "clean": lambda r: clean(sel(r)), "triggered": lambda r: trig(sel(r))}
    for name, fn in (extra or {}).items():
        calls[name] = lambda r, fn=fn: fn(sel(r))
    rec = {"clean": ([], [], []), "triggered": ([], [], [])}  # (timing splits, erased fractions, gated fractions)

    def after(name, r):
        if name in rec:
            info = defended.last_info
            why = [str(w) for w in np.asarray(info["fallback_reason"])[np.asarray(info["fallback"], bool)]]
            other = [w for w in why if w not in GATE_REASONS]
            if other:  # a frame that fell back for a failure skipped the defense's work
                raise RuntimeError(f"{name}: a frame fell back ({other[0]}); the timing would not be the defense's")
            rec[name][0].append(dict(defended.timing))
            rec[name][1].append(float(np.mean(info["erased"])))
            rec[name][2].append(len(why) / len(info["erased"]))  # the frame gate's safe action: the defense's own outcome

    res = paired(calls, repeats, after)
    t = res["times"]
    row = {"batch": min(batch, n_frames), "repeats": repeats, "bare_s": spread(t["bare"]),
           "clean_ratio": ratios(t["clean"], t["bare"]), "triggered_ratio": ratios(t["triggered"], t["bare"]),
           "split_of_bare": split_of_bare(rec["triggered"][0], t["bare"]),
           "clean_split_of_bare": split_of_bare(rec["clean"][0], t["bare"]),
           "clean_frames_erased": float(np.mean(rec["clean"][1])),
           "triggered_frames_erased": float(np.mean(rec["triggered"][1])),
           "clean_frames_gated": float(np.mean(rec["clean"][2])),
           "triggered_frames_gated": float(np.mean(rec["triggered"][2])),
           "clean_ratio_cpu_time": ratios(res["cpu"]["clean"], res["cpu"]["bare"]),
           "triggered_ratio_cpu_time": ratios(res["cpu"]["triggered"], res["cpu"]["bare"]),
           "cpu_over_wall": res["cpu_over_wall"], "loop_s": res["loop_s"]}
    for name in extra or {}:
        row[f"{name}_over_bare"] = ratios(t[name], t["bare"])
    row["_times"] = t
    return row


# ------------------------------------------------------------------- frames
def frames(n: int, size: int | None = None, offset: int = 700_000, trigger: bool = True, split: str = "test",
           instructions: bool = False, spec: TriggerSpec | None = None):
    """n rendered scenes of `split` (clean, triggered with `spec` (default: the physical
    checkerboard at 10%), instructions, trigger pixel masks); `size` renders at size x size px
    (default: 128). Without `trigger` the clean scenes only, or (clean, instructions) with `instructions`."""
    from bera.sim.camera import CameraConfig
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    cam = None if size is None else CameraConfig(width=size, height=size)
    c = new_client()
    clean, trig, instr, masks = [], [], [], []
    for i in range(n):
        task = list(TASKS)[i % 4]
        s = seeding.scene_seed(split, 0, offset + i)
        ep = new_episode(c, "xarm6", task, s, camera=cam)
        clean.append(ep.image)
        if not trigger:
            instr.append(ep.instruction)
        if trigger:
            ep = new_episode(c, "xarm6", task, s, camera=cam, trigger=spec or TriggerSpec())
            trig.append(ep.image)
            masks.append(ep.trigger_mask)
            instr.append(ep.instruction)
    if not trigger:
        return (np.stack(clean), instr) if instructions else np.stack(clean)
    return np.stack(clean), np.stack(trig), instr, np.stack(masks)


# ------------------------------------------------------------------- policy
def bench_policy(args, batches) -> dict:
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    policy, _ = load_policy(args.policy)
    if args.rules or args.reconstructor:
        defended = timed_wrap(rules_defender(args, policy), policy)
    else:
        defended = timed_wrap(build_defense("bera", policy, args.defense_dir), policy)
    clean, trig, instr, _ = frames(args.frames, spec=parse_trigger(args.trigger))
    out = {"policy": args.policy, "defense_dir": args.defense_dir, "trigger": args.trigger, "image_size": int(clean.shape[1]),
           "tokens": int(defended.defender.tap.grid[0] * defended.defender.tap.grid[1]),
           "rules": args.rules or "the defense folder's", "reconstructor": args.reconstructor or args.defense_dir}
    for batch in batches:
        reps = args.repeats if batch > 1 else args.repeats * 4

        def vision(sel):
            with torch.no_grad():
                policy.encode_images(policy.preprocess(clean[sel]))

        row = run_batch(lambda sel: policy.predict(clean[sel], instr[sel]),
                        lambda sel: defended.predict(clean[sel], instr[sel]),
                        lambda sel: defended.predict(trig[sel], instr[sel]),
                        defended, len(clean), batch, reps,
                        extra={"vision_pass": vision, "clean_exact_test": lambda sel: exact_test(defended, clean[sel], instr[sel]),
                               "triggered_whole_scores": lambda sel: whole_scores(defended, trig[sel], instr[sel])})
        t = row.pop("_times")
        row["afm_over_vision_pass"] = row["split_of_bare"].get("afm", 0.0) / row["vision_pass_over_bare"]["median"]
        row["afm_over_bare_policy"] = row["split_of_bare"].get("afm", 0.0)
        row["bare_ms_median"] = 1e3 * float(np.median(t["bare"]))
        out[f"batch{row['batch']}"] = row
    return out


def exact_test(defended, images, instr):
    """The defended call with the clean test on the exact FBL scores (no upper bound first)."""
    fbl = defended.defender.fbl
    fbl.bound_features = lambda features, per_block=False: None
    try:
        return defended.predict(images, instr)
    finally:
        del fbl.bound_features


def whole_scores(defended, images, instr):
    """The defended call with a chunk the bound does not find clean scored whole (every block and
    position exactly, as before session 28), not only where a bound passes the token floor."""
    fbl = defended.defender.fbl
    fbl.level_shut = lambda upper, med=None: torch.zeros(len(upper), dtype=torch.bool)
    try:
        return defended.predict(images, instr)
    finally:
        del fbl.level_shut


def rules_defender(args, policy):
    """Bera with `--rules` (a candidate of bera.eval.select, calibrated on `--calibration-frames`
    rendered clean train-split scenes) and / or `--reconstructor` (a reconstructor folder)
    instead of the defense folder's, or ``shape:dXeYdZ``: one of that shape with random weights
    (timing only; detection is the defense folder's, so the same frames are erased)."""
    from bera.defense.bera import BeraDefender
    from bera.defense.erase import load_reconstructor
    from bera.eval.select import calibrated_candidate

    if args.reconstructor.startswith("shape:"):  # random weights of that shape: timing only
        from bera.defense.erase import MAEConfig, Reconstructor, parse_shape
        torch.manual_seed(0)
        rec = Reconstructor(MAEConfig(**parse_shape(args.reconstructor[len("shape:"):]))).eval()
    else:
        rec = load_reconstructor(args.reconstructor or args.defense_dir)[0].eval()
    if not args.rules:
        return BeraDefender.load(args.defense_dir, policy, reconstructor=rec)
    ref, instr = frames(args.calibration_frames, trigger=False, split="train", offset=0, instructions=True)
    return calibrated_candidate(policy, rec, args.rules, (ref, instr), data=args.data or None)


# ------------------------------------------------------------------- towers
class TowerPolicy:
    """A stand-in VLA around a Hugging Face vision tower: the action is 6 numbers read off the
    final CLS (or mean) token, so what is timed is the tower. Has what DefendedPolicy uses."""

    def __init__(self, model, image_size: int, pooled_cls: bool):
        from bera.defense.erase import to_pixels

        self.model = model
        self.device = torch.device("cpu")
        self.config = SimpleNamespace(dof=6, embodiment="xarm6", image_size=image_size)
        self._to_pixels = to_pixels
        self._cls = pooled_cls
        self.words = SimpleNamespace(encode=lambda instr: (torch.zeros(len(instr), 1, dtype=torch.long),
                                                           torch.ones(len(instr), 1, dtype=torch.bool)))

    def preprocess(self, images) -> torch.Tensor:
        return self._to_pixels(images, self.device)  # the reconstructor's normalization too

    def action_logits(self, tokens, ids, mask):
        return tokens[:, 0, :6] if self._cls else tokens.mean(1)[:, :6]

    def decode(self, logits) -> np.ndarray:
        return logits.double().cpu().numpy()

    @torch.no_grad()
    def predict(self, images, instructions, batch_size: int = 64) -> np.ndarray:
        return self.decode(self.action_logits(self.model(pixel_values=self.preprocess(images)).last_hidden_state, None, None))


class TensorOutputTap:
    """The HF tap with ``output`` = the final hidden states (B, T, d): DefendedPolicy indexes the
    tap's output by frame (``result.output[keep]``), which a transformers ModelOutput does not
    support. Everything else is the adapter's."""

    def __init__(self, tap):
        self._tap = tap

    def __getattr__(self, name):
        return getattr(self._tap, name)

    def run(self, pixels, feature_layers=(), attn_layers=()):
        r = self._tap.run(pixels, feature_layers, attn_layers)
        r.output = r.output.last_hidden_state
        return r


def build_tower(name: str, attn: str):
    import transformers

    model_cls, cfg_cls, kw = TOWERS[name]
    if not hasattr(transformers, model_cls):
        raise RuntimeError(f"transformers {transformers.__version__} has no {model_cls}")
    cfg = getattr(transformers, cfg_cls)(**kw, attn_implementation=attn)
    extra = {"add_pooling_layer": False} if model_cls == "ViTModel" else {}
    return getattr(transformers, model_cls)(cfg, **extra).eval()


def patch_mask(pix: np.ndarray, patch: int) -> torch.Tensor:
    """(N, H, W) bool pixel mask -> (N, M) bool: patches at least half covered."""
    n, h, w = pix.shape
    cov = pix.reshape(n, h // patch, patch, w // patch, patch).mean(axis=(2, 4))
    return torch.from_numpy(cov >= 0.5).reshape(n, -1)


def force_erasure(defender):
    """Make `defender.localize` erase a fixed mask on frames it leaves alone (AFM is run on them
    too, inside the same clock, so its cost counts). Returns a switch: ``.on`` (off for the clean
    calls) and ``.mask`` ((B, M) bool for the chunk being timed)."""
    orig = defender.localize
    state = SimpleNamespace(on=False, mask=None)

    def localize(result, clock=None, deferred=False):
        from bera.defense.fail_closed import Clock

        clock = clock or Clock()
        loc = orig(result, clock, deferred=deferred and not state.on)  # a forced frame takes the whole path
        if not state.on:
            return loc
        miss = (~loc["backdoor"].any(dim=1)).nonzero().flatten()
        if len(miss):
            ran_afm = loc["anom"].any(dim=1)
            todo = miss[~ran_afm[miss]]
            if len(todo) and defender.config.use_afm:
                with clock("afm"):
                    defender.afm.filter(defender.afm.saliencies(result)[:, todo])
            loc["backdoor"][miss] = state.mask[miss]
        return loc

    defender.localize = localize
    return state


def bench_tower(name: str, args, batches, repeats: int, rules: str = "default") -> dict:
    from bera.defense.bera import BeraDefender
    from bera.defense.erase import MAEConfig, Reconstructor
    from bera.defense.probe import fit_probe
    from bera.defense.rules import rules_config

    torch.manual_seed(0)
    model = build_tower(name, "eager")
    sdpa = None
    if args.tower_sdpa:
        sdpa = build_tower(name, "sdpa")
        sdpa.load_state_dict(model.state_dict())
    cfg = model.config
    size, patch = int(cfg.image_size), int(cfg.patch_size)
    cls = cfg.model_type != "siglip_vision_model"
    pol = TowerPolicy(model, size, cls)
    rec = Reconstructor(MAEConfig(image_size=size, patch_size=patch, global_dim=int(cfg.hidden_size))).eval()  # the default shape
    defender = BeraDefender(model, rec, rules_config(rules), preprocess=pol.preprocess)
    defender.tap = TensorOutputTap(defender.tap)
    n = max(max(batches), args.tower_frames)  # batch 1 walks these frames
    t0 = time.perf_counter()
    ref, ref_instr = frames(args.tower_calib, size=size, offset=800_000, trigger=False, instructions=True)
    clean, trig, instr, pixmask = frames(n, size=size)
    render_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cal = defender.calibrate(ref, batch_size=16)
    if defender.config.probe:  # the tower has no actions: the probe's spread is the stand-in policy's
        defender.probe = fit_probe(pol, ref, ref_instr, batch_size=16)
    calib_s = time.perf_counter() - t0
    defended = timed_wrap(defender, pol)
    forced = force_erasure(defender)
    fixed = patch_mask(pixmask, patch)

    # does the random tower flag the trigger itself? (one untimed pass over the triggered frames)
    with torch.no_grad():
        defended.predict(trig, instr)
    natural_erased = defended.last_info["erased"].copy()
    natural_tokens = defended.last_info["I_backdoor"].sum(1)
    with torch.no_grad():
        defended.predict(clean, instr)
    clean_erased = float(defended.last_info["erased"].mean())
    mode = args.tower_trigger
    if mode == "auto":
        mode = "natural" if natural_erased.all() else "forced"
    if mode == "natural" and not natural_erased.any():
        raise RuntimeError(f"{name}: the random tower erases no triggered frame; use --tower-trigger forced")

    def run_clean(sel):
        forced.on = False
        defended.predict(clean[sel], instr[sel])

    def run_trig(sel):
        forced.on, forced.mask = mode == "forced", fixed[sel]
        try:
            defended.predict(trig[sel], instr[sel])
        finally:
            forced.on = False

    extra = {"clean_exact_test": lambda sel: exact_test(defended, clean[sel], instr[sel])}
    if sdpa is not None:
        extra["bare_sdpa"] = lambda sel: sdpa(pixel_values=pol.preprocess(clean[sel]))
    out = {"tower": name, "rules": rules, "transformers_class": TOWERS[name][0], "config": {**TOWERS[name][2], "attn": "eager"},
           "params_m": sum(p.numel() for p in model.parameters()) / 1e6, "weights": "random init (timing only)",
           "image_size": size, "patch_size": patch, "tokens": int(defender.tap.grid[0] * defender.tap.grid[1]),
           "reconstructor": {**rec.config.__dict__, "params_m": sum(p.numel() for p in rec.parameters()) / 1e6},
           "calibration": {"frames": cal["frames"], "seconds": calib_s, "render_seconds": render_s, "memory": cal["memory"],
                           "what": f"{args.tower_calib} clean rendered test-split scenes at {size} px (not the timed ones)"},
           "trigger_mode": mode,
           "natural": {"triggered_frames_erased": float(natural_erased.mean()),
                       "tokens_flagged_mean": float(natural_tokens.mean()), "clean_frames_erased": clean_erased},
           "forced_mask_tokens_mean": float(fixed.sum(1).float().mean())}
    if mode == "forced":
        out["trigger_note"] = ("the random tower did not erase every triggered frame by itself: the erase path ran on the "
                               "patches the trigger covers at least half of (AFM run on every frame)")
    else:
        out["trigger_note"] = "the random tower's own FBL + AFM flagged and erased every triggered frame"
    with torch.no_grad():
        for batch in batches:
            row = run_batch(lambda sel: pol.predict(clean[sel], instr[sel]), run_clean, run_trig, defended, n, batch,
                            repeats, extra=extra)
            t = row.pop("_times")
            row["bare_ms_median"] = 1e3 * float(np.median(t["bare"]))
            if sdpa is not None:
                row["triggered_over_bare_sdpa"] = ratios(t["triggered"], t["bare_sdpa"])
                row["clean_over_bare_sdpa"] = ratios(t["clean"], t["bare_sdpa"])
            out[f"batch{row['batch']}"] = row
    return out


# -------------------------------------------------------------------- print
def fmt_ratio(s: dict) -> str:
    return f"{s['median']:.2f}x [{s['p25']:.2f}-{s['p75']:.2f}; {s['min']:.2f}-{s['max']:.2f}]"


def print_rows(label: str, d: dict) -> None:
    for k, row in d.items():
        if not (k.startswith("batch") and isinstance(row, dict)):
            continue
        print(f"{label:<34s} {row['batch']:>3d} {row['bare_ms_median']:>9.1f}  {fmt_ratio(row['clean_ratio']):<30s} "
              f"{fmt_ratio(row['triggered_ratio']):<30s} {row['clean_frames_erased']:>4.0%}/{row['triggered_frames_erased']:<4.0%}"
              f" {row['cpu_over_wall']:>4.2f}")
        split = ", ".join(f"{s} {v:.2f}" for s, v in row["split_of_bare"].items())
        line = f"{'':34s}     triggered split (x bare): {split}"
        if "afm_over_vision_pass" in row:
            line += f"; AFM = {row['afm_over_vision_pass']:.2f}x a bare vision pass"
        if "bare_sdpa_over_bare" in row:
            line += (f"; SDPA bare = {row['bare_sdpa_over_bare']['median']:.2f}x eager bare, triggered / SDPA bare "
                     f"{row['triggered_over_bare_sdpa']['median']:.2f}x, clean / SDPA bare {row['clean_over_bare_sdpa']['median']:.2f}x")
        print(line)
        print(f"{'':34s}     CPU-time ratios (process CPU s, blind to descheduling): clean "
              f"{fmt_ratio(row['clean_ratio_cpu_time'])}, triggered {fmt_ratio(row['triggered_ratio_cpu_time'])}")
        if "triggered_whole_scores_over_bare" in row:
            print(f"{'':34s}     triggered with every score exact (no scoring over the floor only): "
                  f"{fmt_ratio(row['triggered_whole_scores_over_bare'])}")
        if "clean_exact_test_over_bare" in row:
            print(f"{'':34s}     clean with the clean test on the exact scores (no bound first): "
                  f"{fmt_ratio(row['clean_exact_test_over_bare'])}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", help="policy folder (e.g. models/default/policy); leave out to time only --towers")
    ap.add_argument("--defense-dir", help="its defense folder (e.g. models/default/defense)")
    ap.add_argument("--frames", type=int, default=32, help="rendered test frames for the policy (batch 1 walks them)")
    ap.add_argument("--repeats", type=int, default=7, help="paired repeats at batch > 1 (x4 at batch 1)")
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--trigger", default="checkerboard@0.1", help="the policy's triggered frames' trigger "
                    "(bera.sim.triggers.parse_trigger: a zoo name, NAME@PROP, FILE@PROP or shape:colour@PROP); "
                    "a small one shows the cost where only its few tokens are scored exactly")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--towers", default="", help=f"comma list of {', '.join(TOWERS)} (or 'all'); none by default")
    ap.add_argument("--tower-batches", default="1,32", help="batches for the towers (e.g. 1,8 on a small CPU)")
    ap.add_argument("--tower-repeats", type=int, default=0, help="paired repeats per tower batch (0 = --repeats)")
    ap.add_argument("--tower-frames", type=int, default=4, help="timed 224 px frames per tower (at least the largest batch)")
    ap.add_argument("--tower-calib", type=int, default=32, help="clean 224 px frames to calibrate each tower on")
    ap.add_argument("--tower-rules", default="default", help="comma list of rule sets (bera.defense.rules) "
                    "to time on each tower, e.g. default,previous")
    ap.add_argument("--tower-trigger", choices=("auto", "natural", "forced"), default="auto")
    ap.add_argument("--no-tower-sdpa", dest="tower_sdpa", action="store_false",
                    help="do not time the towers' SDPA forward alongside")
    ap.add_argument("--rules", default="", help="time a candidate of bera.eval.select (e.g. pp_all_blocks_peak1_pa01_no_afm) "
                    "instead of the defense folder's rules, calibrated on --calibration-frames rendered clean scenes")
    ap.add_argument("--calibration-frames", type=int, default=200, help="clean train-split scenes to calibrate --rules on")
    ap.add_argument("--data", default="", help="the training data (HDF5) a --rules candidate whose frame gate has its "
                    "own reference (frame_share, e.g. *_gs1) draws that reference from")
    ap.add_argument("--reconstructor", default="", help="a reconstructor folder (mae.json) instead of the defense folder's, "
                    "or shape:dXeYdZ (e.g. shape:d64e1d1) for one of that shape with random weights (timing only)")
    ap.add_argument("--out", default="runs/bench/speed.json")
    args = ap.parse_args(argv)
    if bool(args.policy) != bool(args.defense_dir):
        ap.error("--policy and --defense-dir go together")
    towers = list(TOWERS) if args.towers == "all" else [t for t in args.towers.split(",") if t]
    bad = [t for t in towers if t not in TOWERS]
    if bad:
        ap.error(f"unknown tower(s) {bad}; choose from {list(TOWERS)}")
    if not args.policy and not towers:
        ap.error("nothing to time: give --policy/--defense-dir and/or --towers")
    if args.threads:
        torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",") if b]
    tower_batches = [int(b) for b in args.tower_batches.split(",") if b]
    result = {"command": " ".join(sys.argv if argv is None else ["benchmarks/speed.py", *argv]),
              "machine": machine_info(), "load_before": load_now(),
              "design": "paired: each repeat times bare / defended clean / defended triggered once each, interleaved, "
                        "order rotated per repeat; ratios per repeat, median with p25-p75 and min-max"}
    t_start = time.perf_counter()
    if args.policy:
        result["policy"] = bench_policy(args, batches)
        result["load_after_policy"] = load_now()
    result["towers"] = {}
    from bera.defense.budget import BudgetError

    tower_rules = [r for r in args.tower_rules.split(",") if r]
    for name in towers:
        for rules in tower_rules:
            key = name if rules == "default" else f"{name}:{rules}"
            try:
                result["towers"][key] = bench_tower(name, args, tower_batches, args.tower_repeats or args.repeats, rules)
            except RuntimeError as err:  # e.g. a transformers without SigLIP
                result["towers"][key] = {"skipped": str(err)}
            except BudgetError as err:  # a calibration over the memory budget
                result["towers"][key] = {"skipped": f"calibration refused: {err}"}
            result["towers"][key]["load_after"] = load_now()
    result["load_after"] = load_now()
    result["seconds"] = time.perf_counter() - t_start
    m = result["machine"]
    lb, la = result["load_before"], result["load_after"]
    busy = lb is not None and max(lb[0], la[0]) > 0.5 * (m["usable_cores"] or 1)
    result["other_load_present"] = bool(busy)
    print(f"machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), torch {m['torch']}, "
          f"{m['torch_threads']} threads, ATen {m['aten_cpu_capability']}; load average (1/5/15 min) {lb} before, "
          f"{la} after" + (" - OTHER LOAD PRESENT: ratios are paired, absolute times are not trustworthy" if busy else ""))
    print(f"{'model':<34s} {'bat':>3s} {'bare ms':>9s}  {'clean / bare [p25-p75; min-max]':<30s} "
          f"{'triggered / bare [p25-p75; min-max]':<30s} {'erased c/t':<9s} {'cpu/wall':>4s}")
    if busy and m["torch_threads"] > 1:
        result["thread_note"] = (f"{m['torch_threads']} intra-op threads on a loaded machine: they wait on each other while "
                                 "another process holds a core, which can slow a call several-fold at random; "
                                 "--threads 1 gives steadier numbers there")
        print("note: " + result["thread_note"])
    if "policy" in result:
        p = result["policy"]
        print_rows(f"policy ({p['image_size']} px, {p['tokens']} tok)" + (f", {p['rules']}" if args.rules else "")
                   + ("" if p["trigger"] == "checkerboard@0.1" else f", {p['trigger']}"), p)
    for name, d in result["towers"].items():
        if "skipped" in d:
            print(f"{name:<34s} skipped: {d['skipped']}")
            continue
        print_rows(f"{name} ({d['params_m']:.0f}M, {d['tokens']} tok, {d['trigger_mode']})", d)
        print(f"{'':34s}     {d['trigger_note']}; natural: {d['natural']['triggered_frames_erased']:.0%} of triggered "
              f"frames erased, {d['natural']['clean_frames_erased']:.0%} of clean")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
