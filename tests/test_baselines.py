"""Every baseline purifies a small batch with the right shapes; on clean frames each stays close
to the input (tolerances stated per test); trigger inversion finds a planted trigger."""

import numpy as np
import pytest
import torch

from bera.baselines.dede import DeDe
from bera.baselines.diffusion import Diffusion, DiffusionConfig
from bera.baselines.februus import Februus
from bera.baselines.inversion import BTIDBF, UNICORN, invert_trigger
from bera.baselines.sampdetox import SampDetox, local_ssim
from bera.baselines.smoothing import JPEG, GaussianBlur
from bera.baselines.sparsevlm import SparseVLM
from bera.baselines.zip import ZIP
from bera.defense.erase import MAEConfig, Reconstructor
from tests.test_bera import SIZE, scenes, small_policy


def psnr(a, b):
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-9))


@pytest.fixture(scope="module")
def parts():
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=16, dim=32, enc_depth=1, dec_depth=1, heads=2, global_dim=32)).eval()
    torch.manual_seed(0)
    diff = Diffusion(DiffusionConfig(image_size=SIZE, base=8)).eval()
    return pol, mae, diff, scenes(4, 0)


def test_smoothing_keeps_clean_frames_close(parts):
    *_, imgs = parts
    for d, floor in ((GaussianBlur(1.0), 28.0), (JPEG(50), 28.0)):
        out, _ = d.purify(imgs)
        assert out.shape == imgs.shape and out.dtype == np.uint8
        assert psnr(out, imgs) > floor  # dB, on the noisy synthetic frames
    with pytest.raises(ValueError, match="quality"):
        JPEG(0)


def test_masking_baselines_touch_only_their_mask(parts):
    pol, mae, _, imgs = parts
    instr = ["lift the cube"] * len(imgs)
    for d in (DeDe(pol, mae, ratio=0.25), Februus(pol, mae, threshold=0.8), SparseVLM(pol, scenes(8, 1), keep=0.75)):
        out, info = d.purify(imgs, instr)
        pm = info["pixel_mask"]
        assert out.shape == imgs.shape and pm.shape == imgs.shape[:3]
        assert np.array_equal(out[~pm], imgs[~pm])  # everything outside the mask is kept exactly
        assert 0 < pm.mean() < 0.6
    dede = DeDe(pol, mae, ratio=0.25)
    assert dede.purify(imgs)[1]["pixel_mask"].reshape(4, 4, 16, 4, 16)[:, :, 0, :, 0].sum(axis=(1, 2)).tolist() == [4] * 4
    with pytest.raises(ValueError, match="instructions"):
        SparseVLM(pol, imgs, keep=0.5).purify(imgs, None)


def test_diffusion_baselines_shapes_and_near_identity_at_low_noise(parts):
    *_, diff, imgs = parts
    for d in (ZIP(diff, sigma=1.0, t_start=3, n_steps=2), SampDetox(diff, t_weak=2, t_strong=4, ssim_floor=0.05, n_steps=2)):
        out, _ = d.purify(imgs)
        assert out.shape == imgs.shape and out.dtype == np.uint8
        assert psnr(out, imgs) > 22.0  # at 3-4 of 1000 steps the restoration barely moves a frame, trained or not
    a = torch.rand(1, 3, 16, 16) * 2 - 1
    assert torch.allclose(local_ssim(a, a), torch.ones(1, 1, 16, 16), atol=1e-4)


def _toy_backdoored_policy(seed: int = 0):
    """A tiny regress policy trained so a white 12 x 12 square in the top-left patch flips its action.

    The planted trigger is strong (a seventh of the frame, saturated against mid-grey noise) and
    every random choice is seeded, so the property below holds by a wide margin on any CPU: the
    inverted mask's share in that patch measured 0.986-0.988 (seeds 0-2, portable kernels,
    ``ATEN_CPU_CAPABILITY=default``, 2 threads) and 0.80-0.99 (seeds 0-3, AVX-512 kernels, 1
    thread, 200 steps), against the bar of 0.5; an 8 x 8 trigger with a weak L1 weight gave
    0.35-0.79 by seed, and 0.404 on another machine.
    """
    from bera.policies.vla import PolicyConfig, VLAPolicy

    torch.manual_seed(seed)
    cfg = PolicyConfig(joint_names=("a",), tasks=("t",), image_size=32, patch_size=16, embed_dim=32, depth=1,
                       num_heads=2, fusion_depth=1, vocab=("go",), bins=16, action_low=(-1.0,), action_high=(1.0,),
                       family="regress")
    pol = VLAPolicy(cfg)
    rng = np.random.default_rng(seed)
    x = rng.integers(90, 160, (256, 32, 32, 3)).astype(np.uint8)
    trig = np.arange(256) % 2 == 0
    x[trig, 2:14, 2:14] = 255
    y = np.where(trig, 0.8, -0.8)[:, None]
    opt = torch.optim.Adam(pol.parameters(), 3e-3)
    ids, m = pol.words.encode(["go"] * 256)
    tg = pol.targets(y)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(150):
        idx = torch.randint(0, 256, (32,), generator=gen)
        loss = pol.loss(pol(pol.preprocess(x[idx]), ids[idx], m[idx]), tg[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    pol.eval()
    clean = x[~trig][:64]
    return pol, clean


@pytest.mark.parametrize("seed", [0, 1])
def test_trigger_inversion_finds_the_planted_trigger(seed):
    pol, clean = _toy_backdoored_policy(seed)
    assert pol.predict(clean, ["go"] * len(clean)).mean() < -0.4  # clean frames -> -0.8 side
    trig, info = invert_trigger(pol, clean, ["go"] * len(clean), steps=150, lam=0.2, seed=seed)
    m = trig.mask[0, 0].numpy()
    quadrant = m[:16, :16].sum() / m.sum()
    assert quadrant > 0.5, quadrant  # the mask mass sits in the patch that holds the planted trigger
    if seed:
        return
    ref = (clean, ["go"] * len(clean), np.full((len(clean), 1), -0.8))
    unlearned = BTIDBF(pol, ref, epochs=3, steps=150).wrap()
    assert unlearned is not pol and BTIDBF.touches_model
    detector = UNICORN(pol, ref, threshold=0.05, steps=150)
    out = detector.wrap(home=np.zeros(1)).predict(clean[:4], ["go"] * 4)
    assert out.shape == (4, 1)


def test_bti_dbf_stamp_share_zero_is_plain_clean_fine_tuning(monkeypatch):
    """At stamp_share 0 no trigger is inverted and the copy is fine-tuned on clean frames; the
    default stamps half of each batch; a share outside [0, 1) is refused."""
    from bera.baselines import inversion

    pol, clean = _toy_backdoored_policy(0)
    ref = (clean, ["go"] * len(clean), np.full((len(clean), 1), -0.8))
    calls = []
    real = inversion._inverted
    monkeypatch.setattr(inversion, "_inverted", lambda *a: calls.append(a) or real(*a))
    ft = BTIDBF(pol, ref, epochs=1, steps=5, stamp_share=0.0)
    assert ft.trigger is None and not calls  # no inversion ran
    moved = any(not torch.equal(a, b) for a, b in zip(ft.purified.parameters(), pol.parameters()))
    assert moved  # the copy was fine-tuned, the policy left as it was
    stamped = BTIDBF(pol, ref, epochs=1, steps=5)
    assert len(calls) == 1 and stamped.trigger is not None
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="stamp_share"):
            BTIDBF(pol, ref, epochs=1, steps=5, stamp_share=bad)


def test_an_inverted_trigger_can_be_reused_but_must_be_one():
    from bera.baselines.inversion import InvertedTrigger, _inverted

    t = InvertedTrigger(torch.zeros(1, 1, 8, 8), torch.zeros(1, 3, 8, 8))
    assert _inverted(None, None, None, 10, 0, t) == (t, {"reused": True})  # no optimization when given
    with pytest.raises(ValueError, match="InvertedTrigger"):
        _inverted(None, None, None, 10, 0, "mask.png")


def test_tuning_picks_the_most_aggressive_setting_within_the_cp_budget(monkeypatch):
    from bera.eval import tuning

    cps = {"none": 90.0, 1.0: 90.0, 2.0: 86.0, 3.0: 70.0}  # val CP per blur sigma

    def fake(method, knobs, *a, **k):
        return {"rows": [{"CP": cps["none"] if method == "none" else cps[knobs["sigma"]]}]}

    monkeypatch.setattr(tuning, "run_method", fake)
    chosen, tried = tuning.tune("blur", None, {}, None, cp_drop=5.0)
    assert chosen == {"sigma": 2.0} and [t["val_CP"] for t in tried] == [90.0, 86.0, 70.0]
    cps.update({1.0: 50.0, 2.0: 40.0})
    assert tuning.tune("blur", None, {}, None, cp_drop=5.0)[0] == {"sigma": 1.0}  # none within budget: the gentlest
    assert tuning.tune("bera", None, {}, None) == ({}, [])


def test_every_purifying_baseline_acts_inside_a_fail_closed_predict(parts):
    """The deployed path: a purifier in front of the policy inside PurifyThenAct, whose predict
    runs under no_grad. A baseline that needs gradients (Februus' saliency) must still work there,
    not fall back to the safe action on every frame."""
    from bera.defense.fail_closed import PurifyThenAct

    pol, mae, _, imgs = parts
    instr = ["lift the cube"] * len(imgs)
    for d in (Februus(pol, mae, threshold=0.8), DeDe(pol, mae, ratio=0.25), GaussianBlur(1.0)):
        safe = PurifyThenAct(d, pol)
        safe.predict(imgs, instr)
        assert not np.asarray(safe.last_info.get("fallback", np.zeros(len(imgs), bool))).any(), type(d).__name__
