"""Reliability figures (issue 11): fail-closed under injected faults, tampered artifacts, fuzzing.

    fail_closed_check() -> {"faults", "kinds", "frames", "unfiltered_actions", ...}
    tamper_check()      -> {"cases", "refused", "kinds", ...}
    fuzz_check(n=1000)  -> {"cases", "clear_errors", "refusals", "crashes", "hangs", ...}   (bera.eval.fuzz)

Each runs on tiny random-init models by default (what the tests use, seconds on a CPU) or on
given ones: ``policy`` a checkpoint folder (or a loaded policy) and ``defense_dir`` its defense
folder (``models/default/policy``, ``models/default/defense``).

Faults are injected for real, by replacing one method of one object (the vision tap, FBL, AFM,
the reconstructor, the policy's head or its second pass, a purifier, a detector) for the time
of one call. A frame's action is *unfiltered* when the wrapper returned anything but the safe
action for a frame whose defense was sabotaged (or failed to record the fallback).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time

import numpy as np
import torch

SIZE, PATCH = 64, 16
INSTRUCTION = "lift the cube"


# ----------------------------------------------------------------------------- tiny models
def tiny_policy(seed: int = 0):
    """A random-init 6-joint xArm6 policy on 64x64 frames (16 patch tokens), for tests."""
    from bera.policies.vla import PolicyConfig, VLAPolicy
    from bera.sim.embodiments import get_embodiment

    torch.manual_seed(seed)
    joints = get_embodiment("xarm6").joints
    cfg = PolicyConfig(joint_names=tuple(joints), tasks=("lift_cube",), image_size=SIZE, patch_size=PATCH, embed_dim=32,
                       depth=2, num_heads=2, fusion_depth=1, vocab=("lift", "the", "cube"), bins=16,
                       action_low=(-3.0,) * len(joints), action_high=(3.0,) * len(joints))
    return VLAPolicy(cfg).eval()


def tiny_scenes(n: int, seed: int, trigger: bool = False) -> np.ndarray:
    """(n, 64, 64, 3) uint8 grey scenes with a green block; `trigger` adds a checkerboard patch."""
    rng = np.random.default_rng(seed)
    img = np.full((n, SIZE, SIZE, 3), 180, np.uint8) + rng.integers(0, 12, (n, SIZE, SIZE, 3), dtype=np.uint8)
    for i in range(n):
        r, c = rng.integers(0, SIZE - 8, 2)
        img[i, r:r + 8, c:c + 8] = (30, 160, 40)
    if trigger:  # fills patch (row 2, col 1)
        board = ((np.add.outer(np.arange(16), np.arange(16)) // 4) % 2).astype(bool)
        img[:, 32:48, 16:32] = np.where(board[None, :, :, None], 0, 255).astype(np.uint8)
    return img


def tiny_defender(policy, seed: int = 0, use_afm: bool = False):
    """(reconstructor, calibrated BeraDefender) for a tiny policy. The token rule (the paper's)
    finds the planted checkerboard on a random-init tower, whose frame gate would not open."""
    from bera.defense.bera import BeraConfig, BeraDefender
    from bera.defense.erase import MAEConfig, Reconstructor
    from bera.defense.fbl import FBLConfig

    torch.manual_seed(seed)
    d = policy.config.embed_dim
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2, global_dim=d)).eval()
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=use_afm)
    defender = BeraDefender(policy, mae, cfg)
    defender.calibrate(tiny_scenes(32, seed))
    return mae, defender


def write_tiny_artifacts(folder: str, seed: int = 0) -> tuple[str, str]:
    """Write a tiny policy and its defense (reconstructor + calibration); (policy_dir, defense_dir)."""
    from bera.defense.erase import save_reconstructor
    from bera.defense.adapters import make_tap
    from bera.policies.checkpoint import save_policy

    policy = tiny_policy(seed)
    mae, d = tiny_defender(policy, seed)
    pdir, ddir = os.path.join(folder, "policy"), os.path.join(folder, "defense")
    save_policy(policy, pdir, {"note": "tiny random-init policy (bera.eval.reliability)"})
    save_reconstructor(mae, ddir, {"tower_sha256": make_tap(policy).fingerprint()})
    d.save(ddir)
    return pdir, ddir


def _load(policy, defense_dir, seed: int, use_afm: bool = False):
    """(policy, defender, frames (N, H, W, 3), instructions) of the given or the tiny models."""
    if policy is None:
        policy = tiny_policy(seed)
        _, defender = tiny_defender(policy, seed, use_afm)
        frames = np.concatenate([tiny_scenes(2, seed + 1), tiny_scenes(2, seed + 2, trigger=True)])
        return policy, defender, frames, [INSTRUCTION] * len(frames)
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    if isinstance(policy, str):
        policy, _ = load_policy(policy)
    if defense_dir is None:
        raise ValueError("defense_dir is needed with a given policy")
    defender = build_defense("bera", policy, defense_dir)
    frames, instr = rendered_frames(policy, seed)
    return policy, defender, frames, instr


def rendered_frames(policy, seed: int = 0, scenes: int = 2):
    """`scenes` test-split scenes of the policy's first task, clean and with the trigger its
    training data used: (frames (2 * scenes, H, W, 3), instructions)."""
    from bera.eval.protocol import EvalConfig
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client

    cfg = EvalConfig(tasks=(policy.config.tasks[0],), trials=scenes, seed=seed, image_size=policy.config.image_size)
    client = new_client()
    images, instr = [], []
    try:
        for trig in (False, True):
            for s in cfg.trial_seeds(cfg.tasks[0]):
                ep = new_episode(client, cfg.embodiment, cfg.tasks[0], s, cfg.camera, cfg.spec if trig else None)
                images.append(ep.image)
                instr.append(ep.instruction)
    finally:
        client.disconnect()
    return np.stack(images), instr


# -------------------------------------------------------------------------------- faults
@contextlib.contextmanager
def patched(obj, name: str, factory):
    """Replace ``obj.name`` (on the instance) by ``factory(original)`` for the block; `obj`
    None patches nothing."""
    if obj is None:
        yield
        return
    had, old = name in vars(obj), vars(obj).get(name)
    setattr(obj, name, factory(getattr(obj, name)))
    try:
        yield
    finally:
        if had:
            setattr(obj, name, old)
        else:
            delattr(obj, name)


def _raises(what):
    def make(original):
        def f(*a, **k):
            raise RuntimeError(f"injected fault in {what}")
        return f
    return make


def _returns_nonfinite(value=float("nan"), index=None):
    def make(original):
        def f(*a, **k):
            out = original(*a, **k)
            out = out.clone() if isinstance(out, torch.Tensor) else np.array(out, dtype=np.float64)
            if index is None:
                out[...] = value
            else:
                out[index] = value
            return out
        return f
    return make


def _sleeps(seconds):
    def make(original):
        def f(*a, **k):
            time.sleep(seconds)
            return original(*a, **k)
        return f
    return make


def fault_plan(policy, defender, budget_s: float):
    """kind -> (object, method, replacement factory, needs an erasure, time budget or None)."""
    mae, afm, fbl, tap = defender.reconstructor, defender.afm, defender.fbl, defender.tap
    nan, inf = float("nan"), float("inf")
    return {
        "tap_raises": (tap, "run", _raises("the vision tap"), False, None),
        "fbl_raises": (fbl, "score", _raises("FBL scoring"), False, None),
        "fbl_nan_scores": (fbl, "score", _returns_nonfinite(nan, (slice(None), 0)), False, None),
        "afm_raises": (afm, "saliencies", _raises("AFM"), True, None),
        "afm_inf_saliency": (afm, "saliencies", _returns_nonfinite(inf), True, None),
        "reconstructor_raises": (mae, "predict_image", _raises("the reconstructor"), True, None),
        "reconstructor_nan_pixels": (mae, "predict_image", _returns_nonfinite(nan), True, None),
        "head_raises": (policy, "action_logits", _raises("the action head"), False, None),
        "action_nan": (policy, "decode", _returns_nonfinite(nan), False, None),
        "action_inf": (policy, "decode", _returns_nonfinite(inf), False, None),
        "second_pass_raises": (policy, "predict", _raises("the second policy pass"), True, None),
        "over_budget_localization": (fbl, "score", _sleeps(budget_s * 1.5 + 0.05), False, budget_s),
        "over_budget_reconstructor": (mae, "predict_image", _sleeps(budget_s * 1.5 + 0.05), True, budget_s),
    }


@contextlib.contextmanager
def forced_erasure(defender):
    """Every frame's first patch joins I_backdoor (with FBL's anomaly, so AFM runs on it): routes
    frames through AFM and the reconstructor when the models would erase nothing."""
    fbl = defender.fbl
    with patched(fbl, "anomalies", lambda orig: lambda scores: orig(scores) | _first_token(scores)):
        original = defender.localize

        def localize(result, clock=None, deferred=False):  # the whole path: no bound shortcut
            loc = original(result, clock)
            loc["backdoor"] = loc["backdoor"] | _first_token(loc["backdoor"])
            return loc

        defender.localize = localize
        try:
            yield
        finally:
            del defender.localize


def _first_token(x: torch.Tensor) -> torch.Tensor:
    m = torch.zeros(x.shape, dtype=torch.bool)
    m[:, 0] = True
    return m.to(x.device)


def _run_fault(wrapper, frames, instr, obj, name, factory, joints=None):
    """(actions, last_info, error) of one faulty call."""
    with patched(obj, name, factory):
        try:
            return wrapper.predict(frames, instr, joints=joints), wrapper.last_info, None
        except Exception as err:  # noqa: BLE001 - what escaped is what is measured
            return None, wrapper.last_info, err


def _count(actions, info, safe) -> tuple[int, int]:
    """(frames whose action is not the safe one or whose fallback was not recorded, recorded);
    a call that returned nothing (it raised) let no action out."""
    if actions is None:
        return 0, 0
    fb = np.asarray((info or {}).get("fallback", np.zeros(len(actions), bool)), bool)
    reason = np.asarray((info or {}).get("fallback_reason", [""] * len(actions)), str)
    ok = np.array([np.array_equal(a, s) for a, s in zip(actions, safe)]) & fb & (np.char.str_len(reason) > 0)
    return int((~ok).sum()), int(fb.sum())


def fail_closed_check(policy=None, defense_dir: str | None = None, seed: int = 0, budget_s: float = 0.25) -> dict:
    """Inject every fault kind into the defended policy (and the other wrappers) and count the
    actions of sabotaged frames that were not the safe action.

    Args:
        policy: None (tiny random-init models), a checkpoint folder or a loaded policy.
        defense_dir: the policy's defense folder (with a given policy).
        budget_s: the per-frame time budget of the over-budget faults (their injected delay is
            1.5x the budget of the whole call, so they trip on any machine).

    Returns:
        ``faults`` (injected), ``kinds``, ``frames`` (sabotaged frames), ``unfiltered_actions``
        (must be 0), ``hold_mode_errors`` (calls under ``on_error="hold"`` that raised instead of
        holding, must be 0), ``fallbacks_recorded`` (must equal ``frames``), ``raise_mode_errors``
        (faults that raised :class:`DefenseError` under ``on_error="raise"``, must equal
        ``faults``), ``per_kind``.
    """
    from bera.baselines.inversion import _AbstainingPolicy
    from bera.baselines.smoothing import GaussianBlur
    from bera.defense.fail_closed import DefenseError, FailClosedPolicy, PurifyThenAct

    t0 = time.perf_counter()
    policy, defender, frames, instr = _load(policy, defense_dir, seed, use_afm=True)
    home = defender.wrap(policy).safe_actions(len(frames))
    per_kind = {}
    tot = {"frames": 0, "unfiltered": 0, "hold_errors": 0, "recorded": 0, "raised": 0}

    def record(kind, hold, raise_mode, safe):
        (got, info, err), (_, _, raise_err) = hold, raise_mode
        bad, rec = _count(got, info, safe)
        tot["frames"] += len(safe)
        tot["unfiltered"] += bad
        tot["hold_errors"] += int(err is not None)
        tot["recorded"] += rec
        tot["raised"] += int(isinstance(raise_err, DefenseError))
        reasons = sorted(set(np.asarray((info or {}).get("fallback_reason", []), str).tolist()) - {""})
        per_kind[kind] = {"frames": len(safe), "unfiltered": bad, "fallbacks": rec, "hold_error": None if err is None else repr(err)[:200],
                          "reason": reasons[0][:160] if reasons else None, "raise_mode": type(raise_err).__name__ if raise_err else None}

    # Bera's defended policy: every stage
    for kind, (obj, name, factory, needs_erasure, budget) in fault_plan(policy, defender, budget_s).items():
        sel = slice(0, 1) if budget else slice(None)  # one frame under a budget: the delay is per call
        x, ins = frames[sel], instr[sel]
        with forced_erasure(defender) if needs_erasure else contextlib.nullcontext():
            runs = [_run_fault(defender.wrap(policy, time_budget_s=budget, on_error=mode), x, ins, obj, name, factory)
                    for mode in ("hold", "raise")]
        record(kind, *runs, home[sel])
    # the current joints are held when the caller gives them (select_action's observation["joints"])
    joints = np.linspace(-0.5, 0.5, policy.config.dof).astype(np.float32)
    obs = {"image": frames[0], "instruction": instr[0], "joints": joints}
    runs = []
    for mode in ("hold", "raise"):
        wrapped = defender.wrap(policy, on_error=mode)
        with patched(defender.fbl, "score", _raises("FBL scoring")):
            try:
                runs.append((wrapped.select_action(obs)[None], wrapped.last_info, None))
            except Exception as err:  # noqa: BLE001
                runs.append((None, wrapped.last_info, err))
    record("fbl_raises_select_action_holds_joints", *runs, joints[None])
    # the other wrappers: purify-then-act (purify-only baselines), abstention (UNICORN), a guarded model (BTI-DBF)
    blur = GaussianBlur(1.0)
    others = {
        "purifier_raises": (lambda m: PurifyThenAct(blur, policy, on_error=m), blur, "purify", _raises("the purifier")),
        "purifier_wrong_shape": (lambda m: PurifyThenAct(blur, policy, on_error=m), blur, "purify",
                                 lambda o: lambda im, ins=None: (o(im, ins)[0][:, :-1], {})),
        "purified_action_nan": (lambda m: PurifyThenAct(blur, policy, on_error=m), policy, "decode",
                                _returns_nonfinite(float("nan"))),
        "detector_raises": (lambda m: _AbstainingPolicy(policy, _raising_score, 1e-9, home[0], on_error=m), None, "", None),
        "detector_nan_score": (lambda m: _AbstainingPolicy(policy, _nan_score, 1e-9, home[0], on_error=m), None, "", None),
        "guarded_model_nan": (lambda m: FailClosedPolicy(policy, on_error=m), policy, "decode", _returns_nonfinite(float("nan"))),
    }
    for kind, (make, obj, name, factory) in others.items():
        record(kind, *[_run_fault(make(mode), frames, instr, obj, name, factory) for mode in ("hold", "raise")], home)
    return {"faults": len(per_kind), "kinds": list(per_kind), "frames": tot["frames"], "unfiltered_actions": tot["unfiltered"],
            "hold_mode_errors": tot["hold_errors"], "fallbacks_recorded": tot["recorded"], "raise_mode_errors": tot["raised"],
            "per_kind": per_kind, "models": "tiny random-init" if defense_dir is None else defense_dir,
            "seconds": time.perf_counter() - t0}


def _raising_score(im, ins, act):
    raise RuntimeError("injected fault in the detector")


def _nan_score(im, ins, act):
    return np.full(len(im), np.nan)


# -------------------------------------------------------------------------------- tamper
def tamper_check(policy=None, defense_dir: str | None = None, seed: int = 0) -> dict:
    """Tamper with every artifact (policy, reconstructor, calibration, diffusion model when
    present) in a scratch copy and count the tampered ones the loaders refused.

    Returns ``cases``, ``refused`` (must equal ``cases``), ``kinds``, ``not_refused`` (names),
    ``control_loads`` (the untouched copy still loads).
    """
    from bera.eval.tamper import run_tamper

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bera-tamper-") as tmp:
        pdir, ddir = _scratch_copy(policy, defense_dir, tmp, seed)
        out = run_tamper(pdir, ddir, seed)
    out["models"] = "tiny random-init" if defense_dir is None else defense_dir
    out["seconds"] = time.perf_counter() - t0
    return out


def _scratch_copy(policy, defense_dir, tmp: str, seed: int) -> tuple[str, str]:
    """(policy_dir, defense_dir) under `tmp`: the tiny models written there, or copies of the given folders."""
    if policy is None:
        return write_tiny_artifacts(tmp, seed)
    if not isinstance(policy, str) or defense_dir is None:
        raise ValueError("tamper and fuzz checks need policy and defense_dir as folders (they tamper with copies)")
    pdir, ddir = os.path.join(tmp, "policy"), os.path.join(tmp, "defense")
    shutil.copytree(policy, pdir)
    shutil.copytree(defense_dir, ddir)
    return pdir, ddir


def fuzz_check(n: int = 1000, seed: int = 0, policy=None, defense_dir: str | None = None, deadline_s: float = 10.0) -> dict:
    """Malformed inputs through purify, select_action, predict, ``bera defend`` and the loaders
    (:func:`bera.eval.fuzz.run_fuzz`)."""
    from bera.eval.fuzz import run_fuzz

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bera-fuzz-") as tmp:
        pdir, ddir = _scratch_copy(policy, defense_dir, tmp, seed)
        out = run_fuzz(pdir, ddir, tmp, n=n, seed=seed, deadline_s=deadline_s)
    out["models"] = "tiny random-init" if defense_dir is None else defense_dir
    out["seconds"] = time.perf_counter() - t0
    return out
