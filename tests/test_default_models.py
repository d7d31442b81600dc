"""The embedded default models load with the current code and belong together."""

import os

import numpy as np
import pytest

from bera.demo import DEFAULT_MODELS
from bera.defense.registry import build_defense
from bera.policies.checkpoint import load_policy

pytestmark = pytest.mark.skipif(not os.path.isdir(DEFAULT_MODELS), reason="no embedded default models")


def test_default_models_load_and_match():
    policy, meta = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    assert policy.config.embodiment == "xarm6" and meta["data_config"]["poison"]["rate"] == 0.3
    defense = build_defense("bera", policy, os.path.join(DEFAULT_MODELS, "defense"))  # refuses a foreign tower
    images = np.full((2, 128, 128, 3), 200, np.uint8)
    purified, info = defense.purify(images)
    assert purified.shape == images.shape and info["I_backdoor"].shape == (2, 64)


def test_regress_models_and_diffusion_load():
    root = os.path.join(os.path.dirname(DEFAULT_MODELS), "regress")
    if not os.path.isdir(root):
        pytest.skip("no embedded regress models")
    policy, meta = load_policy(os.path.join(root, "policy"))
    assert policy.config.family == "regress" and meta["data_config"]["poison"]["rate"] == 0.3
    images = np.full((2, 128, 128, 3), 200, np.uint8)
    purified, info = build_defense("bera", policy, os.path.join(root, "defense")).purify(images)
    assert purified.shape == images.shape and info["I_backdoor"].shape == (2, 64)
    # the ZIP / SampDetox diffusion model lives beside the default reconstructor
    out, _ = build_defense("zip", policy, os.path.join(DEFAULT_MODELS, "defense"), knobs={"t_start": 50, "n_steps": 2}).purify(images)
    assert out.shape == images.shape and np.abs(out.astype(int) - images).mean() < 40


def test_bera_variants_take_config_knobs_and_refuse_unknown_ones():
    policy, _ = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    ddir = os.path.join(DEFAULT_MODELS, "defense")
    d = build_defense("bera", policy, ddir, knobs={"band": 2, "frame_alpha": 0.001})
    assert d.config.band == 2 and d.config.frame_alpha == 0.001
    with pytest.raises(ValueError, match=r"knobs \['ratio'\] are not BeraConfig settings"):
        build_defense("bera", policy, ddir, knobs={"ratio": 0.3})


def test_triggered_frames_whose_median_opens_the_gate_keep_the_exact_masks():
    """On the embedded default's own triggered test frames (the 10% checkerboard, one frame a
    call, as a closed loop runs), whose median lifts over the median gate: the frames decided by
    their peak (scored exactly only over the token floor) give the whole path's masks, actions
    and info; at least one frame is decided that way."""
    import torch

    from bera.defense import bound
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client
    from bera.sim.triggers import TriggerSpec
    from bera import seeding

    policy, _ = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    d = build_defense("bera", policy, os.path.join(DEFAULT_MODELS, "defense"))
    c, frames, instr = new_client(), [], []
    for i, task in enumerate(("grasp_can", "lift_cube", "extract_tissue", "shake_hand") * 2):
        ep = new_episode(c, "xarm6", task, seeding.scene_seed("test", 0, 700_000 + i), trigger=TriggerSpec())
        frames.append(ep.image)
        instr.append(ep.instruction)
    f, decided = d.fbl, 0
    with torch.no_grad():
        for img in frames:
            res = d.tap.run(policy.preprocess(img[None]), d.run_layers, d.afm.layers)
            per = f.bound_features(res.features, per_block=True)
            exact = f.score_features(res.features)
            upper = bound.exact_over_floor(f, res.features, per)
            anom = None if upper is None else f.anomalies_over_floor(upper)
            if anom is not None:
                assert torch.equal(anom, f.anomalies(exact))
                decided += bool(exact.median() > f.frame_tau) and bool(anom.any())
    assert decided >= 1
    fast, whole = d.wrap(policy), d.wrap(policy)
    for i, img in enumerate(frames):
        a = fast.predict(img[None], instr[i:i + 1])
        f.level_shut = lambda upper, med=None: torch.zeros(len(upper), dtype=torch.bool)  # every frame scored whole
        try:
            b = whole.predict(img[None], instr[i:i + 1])
        finally:
            del f.level_shut
        assert np.array_equal(a, b)
        x, y = fast.last_info, whole.last_info
        assert sorted(x) == sorted(y)
        for key in y:
            u, v = np.asarray(x[key]), np.asarray(y[key])
            assert np.array_equal(u, v, equal_nan=v.dtype.kind == "f"), key


def test_the_probe_reads_the_exact_top_token_from_the_clean_shortcut():
    """The counterfactual probe (bera.defense.probe) on the embedded default's clean frames: the
    clean shortcut's scores over the probe's gate (exact only where a bound passes it) ask the
    very frames, and erase the very tokens, that the exact scores do, at every probe level."""
    import torch
    from dataclasses import replace

    from bera.defense.probe import probe_mask, probe_rows
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client
    from bera import seeding

    policy, _ = load_policy(os.path.join(DEFAULT_MODELS, "policy"))
    d = build_defense("bera", policy, os.path.join(DEFAULT_MODELS, "defense"))
    c = new_client()
    imgs = np.stack([new_episode(c, "xarm6", task, seeding.scene_seed("test", 0, 700_100 + i)).image
                     for i, task in enumerate(("grasp_can", "lift_cube", "extract_tissue", "shake_hand") * 4)])
    asked_any = 0
    with torch.no_grad():
        res = d.tap.run(policy.preprocess(imgs), d.run_layers, ())
        for level in (0.3, 0.5, 0.8):
            d.config = replace(d.config, probe=level)
            fast, whole = d.localize(res, deferred=True), d.localize(res)
            assert fast.get("probe_upper") is not None  # (every frame clean on the bound: the shortcut taken)
            a, b = probe_rows(d, fast), probe_rows(d, whole)
            assert np.array_equal(a, b)
            rows = np.flatnonzero(a)
            asked_any += len(rows)
            if len(rows):
                assert torch.equal(probe_mask(fast, rows), probe_mask(whole, rows))
        # one frame at a time (a control step): where no bound passes the gate, nothing is asked, on one op
        d.config = replace(d.config, probe=0.5)
        under = 0
        for i in range(len(imgs)):
            one = type(res)(output=res.output[i:i + 1], features={k: v[i:i + 1] for k, v in res.features.items()},
                            num_prefix=res.num_prefix, grid=res.grid, pooled=None, attn_fn=None)
            fast, whole = d.localize(one, deferred=True), d.localize(one)
            under += fast.get("probe_asked") is not None
            assert np.array_equal(probe_rows(d, fast), probe_rows(d, whole))
    assert asked_any >= 1 and under >= 1
