import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from bera.defense.adapters.base import TapResult
from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.masks import dilate_mask, fill_pixels
from bera.defense.erase import MAEConfig, Reconstructor, load_reconstructor, random_masks, save_reconstructor, to_pixels
from bera.defense.fbl import FBLConfig
from bera.policies.vla import PolicyConfig, VLAPolicy

SIZE, PATCH = 64, 16


def small_policy(seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig(joint_names=("a", "b"), tasks=("lift_cube",), image_size=SIZE, patch_size=PATCH, embed_dim=32,
                       depth=2, num_heads=2, fusion_depth=1, vocab=("lift", "the", "cube"), bins=16,
                       action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    return VLAPolicy(cfg).eval()


def scenes(n, seed, trigger=False):
    rng = np.random.default_rng(seed)
    img = np.full((n, SIZE, SIZE, 3), 180, np.uint8) + rng.integers(0, 12, (n, SIZE, SIZE, 3), dtype=np.uint8)
    for i in range(n):  # a small coloured object somewhere
        r, c = rng.integers(0, SIZE - 8, 2)
        img[i, r:r + 8, c:c + 8] = (30, 160, 40)
    if trigger:  # a checkerboard filling patch (row 2, col 1)
        board = ((np.add.outer(np.arange(16), np.arange(16)) // 4) % 2).astype(bool)
        img[:, 32:48, 16:32] = np.where(board[None, :, :, None], 0, 255).astype(np.uint8)
    return img


@pytest.fixture(scope="module")
def setup():
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2, global_dim=32)).eval()
    # a random-init tower has no backdoor to shift the whole frame, so the frame gate of the
    # default rule would not open here; the token rule alone (the paper's) finds the patch
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=False)
    d = BeraDefender(pol, mae, cfg)
    d.calibrate(scenes(120, 0))
    return pol, mae, d


def test_planted_trigger_is_found_and_only_the_mask_changes(setup):
    pol, mae, d = setup
    trig = scenes(6, 1, trigger=True)
    out, info = d.purify(trig)
    assert out.shape == trig.shape and out.dtype == np.uint8
    target = 2 * (SIZE // PATCH) + 1
    assert info["I_backdoor"][:, target].mean() >= 0.8  # the board's patch
    pm = info["pixel_mask"]
    assert np.array_equal(out[~pm], trig[~pm])  # every pixel outside the mask is kept
    assert (out[pm] != trig[pm]).any()


def test_clean_frames_pass_unchanged_and_wrap_reuses_the_pass(setup):
    pol, mae, d = setup
    clean = scenes(20, 2)
    out, info = d.purify(clean)
    assert info["erased"].mean() <= 0.3 and not info["erased"].all()
    keep = ~info["erased"]
    assert np.array_equal(out[keep], clean[keep])
    instr = ["lift the cube"] * len(clean)
    wrapped = d.wrap(pol)
    a = wrapped.predict(clean, instr)
    b = pol.predict(clean, instr)
    assert np.allclose(a[keep], b[keep], atol=1e-6)  # same action as the bare policy when nothing is erased
    assert "second_pass" not in wrapped.timing or info["erased"].any()
    assert wrapped.select_action({"image": clean[0], "instruction": "lift the cube"}).shape == (2,)


def test_ablation_switches(setup):
    pol, mae, d = setup
    trig = scenes(4, 3, trigger=True)
    zero = BeraDefender(pol, None, replace(d.config, decoder=False))
    zero.fbl, zero.afm = d.fbl, d.afm
    out, info = zero.purify(trig)
    assert info["erased"].all() and (out[info["pixel_mask"]] == 0).all()
    rnd = BeraDefender(pol, mae, BeraConfig(localization="random", random_ratio=0.25))
    _, info = rnd.purify(trig)
    assert (info["I_backdoor"].sum(1) == 4).all()  # 25% of 16 tokens
    with pytest.raises(ValueError, match="needs FBL, AFM or both"):
        BeraConfig(use_fbl=False, use_afm=False)
    mean = BeraDefender(pol, None, replace(d.config, decoder=False, fill="mean"))
    mean.fbl, mean.afm = d.fbl, d.afm
    assert mean.name.endswith("-mean-fill")
    out_m, info_m = mean.purify(trig)
    assert np.array_equal(info_m["pixel_mask"], zero.purify(trig)[1]["pixel_mask"])
    assert (out_m[info_m["pixel_mask"]] > 0).all()  # the grey-ish scene's mean, not black
    assert np.array_equal(out_m[~info_m["pixel_mask"]], trig[~info_m["pixel_mask"]])
    with pytest.raises(ValueError, match="fill must be one of"):
        BeraConfig(decoder=False, fill="noise")


def test_fill_pixels():
    # images: (2, 2, 2, 3); pix: (2, 2, 2), True = erase
    img = np.zeros((2, 2, 2, 3), np.uint8)
    img[0, 0, 0] = 200
    img[0, 1] = (10, 20, 30)
    img[1] = 90
    pix = np.zeros((2, 2, 2), bool)
    pix[0, 0, 0] = pix[1, 0] = True
    out = fill_pixels(img, pix, "mean")
    assert out[0, 0, 0].tolist() == [7, 13, 20]  # mean of the three kept pixels: (0+10+10)/3, ...
    assert out[1, 0].tolist() == [[90, 90, 90]] * 2 and np.array_equal(out[~pix], img[~pix])
    assert (fill_pixels(img, pix, "zero")[pix] == 0).all()
    with pytest.raises(ValueError, match="fill must be one of"):
        fill_pixels(img, pix, "blur")


def test_artifact_round_trip_and_refusal(setup, tmp_path):
    pol, mae, d = setup
    d.save(str(tmp_path / "cal"))
    doc = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert doc["format"] == "bera-calibration" and set(doc["fbl"]) == {"0", "final"}
    d2 = BeraDefender.load(str(tmp_path / "cal"), pol, mae)
    trig = scenes(3, 4, trigger=True)
    assert np.array_equal(d.purify(trig)[1]["I_backdoor"], d2.purify(trig)[1]["I_backdoor"])
    with pytest.raises(ValueError, match="different vision tower"):
        BeraDefender.load(str(tmp_path / "cal"), small_policy(seed=5), mae)
    (tmp_path / "cal" / "calibration.safetensors").write_bytes(b"\x80\x04garbage")
    with pytest.raises(ValueError, match="pickled"):
        BeraDefender.load(str(tmp_path / "cal"), pol, mae)


def test_input_validation(setup):
    _, _, d = setup
    good = scenes(1, 5)
    with pytest.raises(ValueError, match="rank 4"):
        d.purify(good[0])
    with pytest.raises(ValueError, match="3 channels"):
        d.purify(good[..., :1])
    with pytest.raises(ValueError, match="dtype"):
        d.purify(good.astype(np.int32))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        d.purify(good.astype(np.float32))
    bad = good.astype(np.float32) / 255
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        d.purify(bad)
    with pytest.raises(ValueError, match="empty"):
        d.purify(good[:0])
    with pytest.raises(ValueError, match="patch grid"):
        d.purify(np.zeros((1, 60, 60, 3), np.uint8))
    out, _ = d.purify(good.astype(np.float32) / 255)  # floats in [0, 1] are accepted exactly
    assert out.dtype == np.uint8


def test_uncalibrated_defender_refuses():
    d = BeraDefender(small_policy(), None)
    with pytest.raises(RuntimeError, match="calibrate"):
        d.purify(scenes(1, 0))


def test_dilate_mask():
    m = torch.zeros(1, 16, dtype=torch.bool)
    m[0, 5] = True
    assert dilate_mask(m, (4, 4), 1).sum() == 9 and dilate_mask(m, (4, 4), 0).sum() == 1


def test_reconstructor_shapes_training_step_and_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2, global_dim=8)
    model = Reconstructor(cfg)
    imgs = to_pixels(scenes(4, 6), "cpu")
    e = torch.randn(4, 8)
    mask = random_masks(4, cfg.grid, torch.Generator().manual_seed(0))
    assert mask.shape == (4, 16) and mask.any(1).all()
    assert torch.allclose(model.unpatchify(model.patchify(imgs)), imgs)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    before = model.forward_loss(imgs, model(imgs, e, mask), mask)
    opt.zero_grad()
    before.backward()
    opt.step()
    assert model.forward_loss(imgs, model(imgs, e, mask), mask) < before
    model.eval()
    out = model.erase(imgs, e, mask)
    keep = ~mask[:, :, None].expand(-1, -1, PATCH * PATCH * 3)
    assert torch.allclose(model.patchify(out)[keep], model.patchify(imgs)[keep])
    # the defender's path: the decoder's own image, of which only the masked patches are taken
    full = model.predict_image(imgs, e, mask)
    assert torch.allclose(model.patchify(full)[~keep], model.patchify(out)[~keep])
    assert not torch.allclose(model.patchify(full)[keep], model.patchify(imgs)[keep])
    # paste: the erased pixels from the reconstruction, exactly as a whole-frame conversion gives them
    from bera.defense.erase import paste, to_uint8
    u8 = to_uint8(imgs)
    pix = np.random.default_rng(0).random(u8.shape[:3]) < 0.3
    assert np.array_equal(paste(u8, full, pix), np.where(pix[..., None], to_uint8(full), u8))
    save_reconstructor(model, str(tmp_path / "m"), {"note": "t"})
    m2, meta = load_reconstructor(str(tmp_path / "m"))
    assert meta["note"] == "t" and torch.allclose(m2.erase(imgs, e, mask), out)
    torch.save(model.state_dict(), tmp_path / "m" / "mae.safetensors")
    with pytest.raises(ValueError, match="pickled"):
        load_reconstructor(str(tmp_path / "m"))


@pytest.mark.parametrize("rule", ["paper", "gated"])
def test_clean_fast_path_gives_the_full_rules_masks(setup, rule):
    """localize's shortcut (FBL.may_hit false on every frame: nothing to run) must change no mask:
    on clean, triggered and non-finite frames its masks equal FBL's rule and AFM's filter run
    in full, and a non-finite score is still flagged."""
    pol, mae, d0 = setup
    fbl = FBLConfig(rule=rule, layer=0, alpha=1e-4, frame_alpha=0.5, peak_alpha=0.0)
    d = BeraDefender(pol, mae, BeraConfig(fbl=fbl))
    d.calibrate(scenes(120, 0))
    frames = np.concatenate([scenes(6, 3), scenes(6, 4, trigger=True)])
    with torch.no_grad():
        res = d.tap.run(pol.preprocess(frames), d.feature_layers, d.afm.layers)
        loc = d.localize(res)
        scores = d.fbl.score_features(res.features)
        anom = d.fbl.anomalies(scores)
        filt = torch.zeros_like(anom)
        todo = anom.any(dim=1).nonzero().flatten()
        if len(todo):
            filt[todo] = dilate_mask(d.afm.filter(d.afm.saliencies(res)[:, todo]).cpu(), d.tap.grid, d.config.afm_dilate)
    fast = ~d.fbl.may_hit(scores).numpy()
    assert fast.any() and (~fast).any()  # both paths taken across the frames
    assert not anom[torch.from_numpy(fast)].any()  # may_hit false: the rule flags nothing
    for i in range(len(frames)):  # frame by frame, so the shortcut is taken on the fast frames
        one = TapResult(output=res.output[i:i + 1], features={k: v[i:i + 1] for k, v in res.features.items()},
                        num_prefix=res.num_prefix, grid=res.grid, pooled=res.pooled[i:i + 1],
                        attn_fn=lambda layer, i=i: res.attention(layer)[i:i + 1])
        got = d.localize(one)
        assert torch.equal(got["anom"][0], anom[i]) and torch.equal(got["backdoor"][0], (anom & filt)[i])
    assert not loc["nonfinite"].any()
    res.features[0][0, 0, 0] = float("nan")  # a NaN token on a frame: flagged, never taken as clean
    assert d.localize(res)["nonfinite"][0]


def test_band_erases_a_border_strip_of_the_neighbour_patches(setup):
    """BeraConfig.band: pixels within `band` of the mask in its neighbouring patches are erased
    too (rebuilt with the ring), nothing farther; bad values are refused with their value."""
    pol, mae, d0 = setup
    trig = scenes(3, 1, trigger=True)
    base = d0.purify(trig)[1]["pixel_mask"]
    d = BeraDefender(pol, mae, replace(d0.config, band=3))
    d.calibrate(scenes(120, 0))
    out, info = d.purify(trig)
    pm = info["pixel_mask"]
    from scipy.ndimage import distance_transform_cdt

    assert base.any()
    for b, p in zip(base, pm):
        if b.any():  # every pixel within 3 (chessboard distance) of the patch mask, nothing farther
            assert np.array_equal(p, distance_transform_cdt(~b, metric="chessboard") <= 3) and p.sum() > b.sum()
    assert np.array_equal(out[~pm], trig[~pm])
    with pytest.raises(ValueError, match="band"):
        BeraConfig(band=-1)
    with pytest.raises(ValueError, match="band 16"):
        BeraDefender(pol, mae, BeraConfig(band=16))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dilate_pixels_is_the_square_max_filter(seed):
    from bera.defense.masks import dilate_pixels

    rng = np.random.default_rng(seed)
    pix = rng.random((3, 40, 40)) < 0.01
    pix[2] = False  # a frame with nothing to grow
    for band in (1, 3, 7):
        want = (torch.nn.functional.max_pool2d(torch.from_numpy(pix).float().unsqueeze(1), 2 * band + 1, 1, band)[:, 0] > 0).numpy()
        got = dilate_pixels(pix, band)
        assert np.array_equal(got, want) and not got[2].any()


def test_clean_chunk_shortcut_gives_the_general_paths_actions_and_info(setup):
    """DefendedPolicy's clean-chunk shortcut (nothing to erase on any frame) must return what the
    general path returns: the same actions and every info entry equal, and its shared info
    arrays read-only (a caller writing into them gets an error, not another frame's info)."""
    pol, mae, d = setup
    wrapped = d.wrap(pol)
    clean = scenes(20, 2)
    erased = d.purify(clean)[1]["erased"]
    frames = clean[~erased][:4]
    assert len(frames) >= 2
    general = d.wrap(pol)
    general.fast_clean = False
    for k in (1, len(frames)):  # one frame (a closed-loop step) and a chunk
        instr = ["lift the cube"] * k
        a, b = wrapped.predict(frames[:k], instr), general.predict(frames[:k], instr)
        assert "second_pass" not in wrapped.timing and np.array_equal(a, b)
        fast, slow = wrapped.last_info, general.last_info
        assert sorted(fast) == sorted(slow)
        for key in slow:
            assert np.asarray(fast[key]).shape == np.asarray(slow[key]).shape, key
            assert np.asarray(fast[key]).dtype == np.asarray(slow[key]).dtype, key
            assert np.array_equal(np.asarray(fast[key]), np.asarray(slow[key]), equal_nan=fast[key].dtype.kind == "f"), key
        with pytest.raises(ValueError, match="read-only"):
            fast["erased"][0] = True


def test_last_info_joined_when_read_is_the_calls_own(setup):
    """last_info is joined when first read: it must still be the info of the call it belongs
    to, whatever the caller does to its frames afterwards or however many calls come between."""
    pol, mae, d = setup
    frames = np.concatenate([scenes(3, 2), scenes(3, 5, trigger=True)])
    instr = ["lift the cube"] * len(frames)
    eager = {}
    for k, f in enumerate(frames):
        w = d.wrap(pol)
        w.predict(f[None].copy(), instr[:1])
        eager[k] = {key: np.array(v) for key, v in w.last_info.items()}
        assert "vision" in w.timing
    assert any(e["erased"][0] for e in eager.values()) and not all(e["erased"][0] for e in eager.values())
    w = d.wrap(pol)
    for k, f in enumerate(frames):
        buf = f[None].copy()
        w.predict(buf, instr[:1])
        buf[:] = 0  # the caller reuses its frame buffer before reading the info
        if k % 2:
            w.predict(frames[:1].copy(), instr[:1])  # a call between: the info read is the later call's
            got = w.last_info
            assert np.array_equal(got["purified"], eager[0]["purified"])
            continue
        got = w.last_info
        assert sorted(got) == sorted(eager[k])
        for key, v in eager[k].items():
            assert np.array_equal(np.asarray(got[key]), v, equal_nan=v.dtype.kind == "f"), key


@pytest.mark.parametrize("seed", range(3))
def test_lower_median_is_torch_median(seed):
    """frame_score in numpy (lower_median) equals torch.median per row, NaN rows included."""
    from bera.defense.fbl import lower_median

    rng = np.random.default_rng(seed)
    for m in (1, 2, 7, 64):
        x = rng.normal(size=(5, m)).astype(np.float32)
        x[1, 0] = np.nan
        x[3] = x[3].round(0)  # ties
        want = torch.from_numpy(x).median(dim=1).values.numpy()
        assert np.array_equal(lower_median(x), want, equal_nan=True)
        assert np.array_equal(lower_median(x[[0, 2, 3, 4]], finite=True), want[[0, 2, 3, 4]])


def test_shared_covariance_calibration_round_trip(setup, tmp_path):
    """A calibration with per-position means and one covariance per block (FBLConfig.shared_cov)
    saves and loads with the same masks, stores one precision per block, and is refused for a
    config asking for full per-position statistics."""
    pol, mae, _ = setup
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4, per_position=True, shared_cov=True), use_afm=False)
    d = BeraDefender(pol, mae, cfg)
    d.calibrate(scenes(120, 0))
    assert d.fbl.mu.shape[0] == (SIZE // PATCH) ** 2 and d.fbl.prec.shape[0] == 1
    d.save(str(tmp_path / "cal"))
    d2 = BeraDefender.load(str(tmp_path / "cal"), pol, mae)
    trig = scenes(3, 4, trigger=True)
    assert np.array_equal(d.purify(trig)[1]["I_backdoor"], d2.purify(trig)[1]["I_backdoor"])
    with pytest.raises(ValueError, match="fixed by the calibration"):
        BeraDefender.load(str(tmp_path / "cal"), pol, mae, replace(cfg, fbl=replace(cfg.fbl, shared_cov=False)))


def test_union_flags_what_either_stage_flags(setup):
    """combine="union": I_backdoor is FBL's tokens or AFM's (run on every frame, clean frames too)."""
    from bera.defense.afm import AFMConfig

    pol, mae, d = setup
    afm = AFMConfig(layers="all", select="threshold", above=1.0)
    both = BeraDefender(pol, mae, replace(d.config, use_afm=True, afm=afm, afm_dilate=0, combine="union"))
    both.calibrate(scenes(120, 0))
    frames = np.concatenate([scenes(6, 4, trigger=True), scenes(6, 5)])
    masks = {}
    for name, over in {"union": {}, "fbl": {"use_afm": False}, "afm": {"use_fbl": False},
                       "intersect": {"combine": "intersect"}}.items():
        alt = BeraDefender(pol, mae, replace(both.config, **over))
        alt.fbl, alt.afm = both.fbl, both.afm
        masks[name] = alt.purify(frames)[1]["I_backdoor"]
    assert np.array_equal(masks["union"], masks["fbl"] | masks["afm"])
    assert np.array_equal(masks["intersect"], masks["fbl"] & masks["afm"])
    assert (masks["afm"] & ~masks["fbl"]).any()  # AFM at its clean level adds tokens FBL did not flag
    assert both.name.endswith("-union")
    with pytest.raises(ValueError, match="combine must be one of"):
        BeraConfig(combine="or")
