"""The frame gate (bera.defense.frame): a frame unlike the clean reference as a whole, with nothing
erased, gets the safe action; its false alarm rate on fresh clean frames follows alpha; it is
stored with the calibration and refused where a calibration lacks it."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender, _frame_layers
from bera.defense.fbl import FBLConfig
from bera.defense.frame import REASON, FrameGate
from tests.test_bera import scenes, small_policy


def _means(n, seed, shift=0.0, layers=2, d=8):
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(layers, d, d, generator=torch.Generator().manual_seed(99))  # one covariance for every call
    v = torch.randn(layers, n, d, generator=g) @ mix
    v[..., 0] += shift
    return v


def _as_features(v):
    """(L, N, d) means -> layer -> (N, M, d) tokens whose mean over M is v."""
    return {l: v[i][:, None, :].expand(-1, 4, -1).clone() for i, l in enumerate((0, 1))}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gate_false_alarms_follow_alpha_and_a_shifted_frame_opens_it(seed):
    gate = FrameGate((0, 1))
    gate.fit(_means(600, seed), np.arange(600) % 5)
    fresh = _as_features(_means(2000, seed + 10))
    for alpha in (0.01, 0.05):
        rate = float(gate.alarm(fresh, alpha)[0].mean())
        assert rate < 3 * alpha + 0.01, (alpha, rate)  # out-of-fold levels: near alpha on fresh frames
    assert gate.threshold(0.01) > gate.threshold(0.05)
    moved = _as_features(_means(200, seed + 20, shift=40.0))
    assert gate.alarm(moved, 0.01)[0].mean() > 0.95
    assert gate.alarm(moved, 0.01, layers=(1,))[0].mean() > 0.95  # one block alone
    with pytest.raises(ValueError, match="alpha"):
        gate.threshold(0.0)
    with pytest.raises(ValueError, match="no statistics for layers"):
        gate.score(fresh, layers=(3,))


def test_gate_score_follows_replaced_statistics():
    """The score's per-block selection is kept between calls and remade when mu or prec is replaced."""
    gate = FrameGate((0, 1))
    gate.fit(_means(200, 5), np.arange(200) % 5)
    f = _as_features(_means(30, 6))
    first = gate.score(f)
    assert torch.equal(gate.score(f), first)  # kept: the same numbers
    gate.mu = gate.mu + 3.0  # every frame now far from the mean
    moved = gate.score(f)
    assert (moved > first).all()
    gate.prec = gate.prec * 2.0
    assert torch.allclose(gate.score(f), 2.0 * moved, rtol=1e-5)
    assert torch.allclose(gate.score(f, layers=(1,)), (gate._m2(torch.stack([f[1].mean(1)]), gate.mu[[1]], gate.prec[[1]])
                                                       / gate._block_levels((1,))[:, None]).amax(0), rtol=1e-5)


def test_gate_state_round_trip():
    gate = FrameGate((0, "final"))
    gate.fit(_means(100, 3), np.arange(100) % 5)
    t, fields = gate.state()
    back = FrameGate.from_state(t, json.loads(json.dumps(fields)))
    f = {0: _means(20, 4)[0][:, None], "final": _means(20, 4)[1][:, None]}
    assert torch.allclose(back.score(f), gate.score(f))
    bad = dict(t, **{"frame.prec": t["frame.prec"][:1]})
    with pytest.raises(ValueError, match="shapes"):
        FrameGate.from_state(bad, fields)
    with pytest.raises(RuntimeError, match="not fitted"):
        FrameGate((0,)).score(f)


def test_frame_blocks_pick_the_deepest():
    layers = (0, 1, 2, 3, 4, 5)
    assert _frame_layers(layers, "last") == (5,)
    assert _frame_layers(layers, "deep") == (3, 4, 5)
    assert _frame_layers(layers, "all") == layers
    assert _frame_layers((0, "final", 2), "last") == ("final",)
    with pytest.raises(ValueError, match="frame_blocks"):
        BeraConfig(frame_blocks="middle")
    with pytest.raises(ValueError, match="frame_alpha"):
        BeraConfig(frame_alpha=0.0)


@pytest.fixture(scope="module")
def gated():
    pol = small_policy(5)
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=False, decoder=False, fill="mean",
                     frame_gate=True, frame_alpha=0.01, frame_blocks="all")
    d = BeraDefender(pol, None, cfg)
    d.calibrate(scenes(120, 0))
    return pol, d


def _gate(first, purified):
    """A stand-in frame gate: `first` on the chunk's frames, `purified` on the purified ones it rechecks."""
    return lambda features, over=1.0: np.array(first if len(next(iter(features.values()))) == len(first) else purified)


@pytest.mark.parametrize("recheck", [False, True])
def test_an_open_gate_gives_the_safe_action_where_nothing_is_erased(gated, monkeypatch, recheck):
    pol, d0 = gated
    d = BeraDefender(pol, None, replace(d0.config, frame_recheck=recheck))
    d.fbl, d.afm, d.frame = d0.fbl, d0.afm, d0.frame
    clean, trig = scenes(4, 50), scenes(2, 60, trigger=True)
    imgs = np.concatenate([clean, trig])
    plain = BeraDefender(pol, None, replace(d.config, frame_gate=False))
    plain.fbl, plain.afm, plain.frame = d.fbl, d.afm, d.frame
    ref = plain.wrap(pol)
    base = ref.predict(imgs, ["lift the cube"] * 6)
    assert ref.last_info["erased"][4:].all() and not ref.last_info["erased"][:4].any()  # the boards are erased
    # the gate open on clean frame 1 and on triggered frame 4; on the purified frames 4 and 5, open on 5
    monkeypatch.setattr(d, "frame_alarm", _gate([False, True, False, False, True, False], [False, True]))
    w = d.wrap(pol, safe_action=(0.25, -0.25))
    got = w.predict(imgs, ["lift the cube"] * 6)
    info = w.last_info
    safe = [1, 5] if recheck else [1]
    kept = [i for i in range(6) if i not in safe]
    assert np.allclose(got[safe], (0.25, -0.25)) and info["fallback"][safe].all()
    assert info["fallback_reason"][1] == REASON
    assert np.allclose(got[kept], base[kept], atol=1e-6)  # an erased frame acts on its purified image
    assert not info["fallback"][kept].any()
    assert list(info["frame_alarm"]) == [False, True, False, False, True, False]
    assert list(info["frame_alarm_purified"]) == ([False] * 5 + [True] if recheck else [False] * 6)
    monkeypatch.setattr(d, "frame_alarm", lambda features, over=1.0: np.zeros(len(next(iter(features.values()))), bool))
    assert np.allclose(d.wrap(pol).predict(imgs, ["lift the cube"] * 6), base, atol=1e-6)  # closed gate: the same actions


@pytest.mark.parametrize("over", [1.0, 2.0])
def test_a_purified_frame_is_judged_at_the_recheck_ratio(gated, monkeypatch, over):
    pol, d0 = gated
    d = BeraDefender(pol, None, replace(d0.config, frame_recheck_ratio=over))
    d.fbl, d.afm, d.frame = d0.fbl, d0.afm, d0.frame
    imgs = np.concatenate([scenes(4, 50), scenes(2, 60, trigger=True)])
    # every unerased frame well inside; the purified frames 4 and 5 at 1.5 and 3 times the threshold
    monkeypatch.setattr(d, "frame_ratio", lambda features: np.array([0.5] * 6 if len(next(iter(features.values()))) == 6
                                                                    else [1.5, 3.0]))
    w = d.wrap(pol, safe_action=(0.25, -0.25))
    got = w.predict(imgs, ["lift the cube"] * 6)
    gated_now = [4, 5] if over == 1.0 else [5]
    assert list(np.flatnonzero(w.last_info["fallback"])) == gated_now
    assert np.allclose(got[gated_now], (0.25, -0.25))
    assert list(w.last_info["frame_alarm_purified"]) == [False] * 4 + [i in gated_now for i in (4, 5)]
    assert d.name.endswith("-recheck2x") if over == 2.0 else "recheck" not in d.name  # rows name the looser recheck


@pytest.mark.parametrize("bad", [0.5, float("inf"), float("nan"), True, "2"])
def test_recheck_ratio_is_validated(bad):
    with pytest.raises(ValueError, match="frame_recheck_ratio"):
        BeraConfig(frame_recheck_ratio=bad)


def test_gate_is_saved_and_refused_where_a_calibration_lacks_it(gated, tmp_path):
    pol, d = gated
    d.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None)
    assert back.config.frame_gate and back.frame is not None
    f = {0: torch.randn(3, 16, 32)}
    assert torch.allclose(back.frame.score(f), d.frame.score(f))
    from bera.artifacts import read_artifact, write_artifact

    doc, t = read_artifact(str(tmp_path), "calibration.json", "calibration.safetensors", "bera-calibration")
    doc.pop("frame")  # a calibration made before the gate (its tensors dropped too)
    old = str(tmp_path / "old")
    write_artifact(old, "calibration.json", "calibration.safetensors", doc, {k: v for k, v in t.items() if not k.startswith("frame.")})
    with pytest.raises(ValueError, match="no frame gate"):
        BeraDefender.load(str(old), pol, None)
    off = BeraDefender.load(str(old), pol, None, replace(d.config, frame_gate=False))  # without the gate it loads
    assert off.frame is None


@pytest.fixture(scope="module")
def fused():
    """A defender whose gate reads the tower's last block and the fusion's states."""
    pol = small_policy(6)
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=False, decoder=False, fill="mean",
                     frame_gate=True, frame_alpha=0.01, frame_fusion=True)
    d = BeraDefender(pol, None, cfg)
    d.calibrate(scenes(120, 0), instructions=["lift the cube"] * 120)
    return pol, d


def test_fusion_states_join_the_gate_and_are_refused_without_instructions(fused, tmp_path):
    pol, d = fused
    assert d.gate_layers == (0, "fusion.cls", "fusion.patches") and d.name.endswith("-frame-fusion")
    with pytest.raises(ValueError, match="needs frame_gate"):
        BeraConfig(frame_fusion=True)
    with pytest.raises(ValueError, match="instructions"):
        BeraDefender(pol, None, d.config).calibrate(scenes(8, 1))
    with pytest.raises(ValueError, match="8 images but 2 instructions"):
        BeraDefender(pol, None, d.config).calibrate(scenes(8, 1), instructions=["lift the cube"] * 2)
    d.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None)
    assert back.gate_layers == d.gate_layers
    states = {"fusion.cls": torch.randn(3, 1, 32), "fusion.patches": torch.randn(3, 16, 32)}
    assert np.allclose(back.frame_ratio(states), d.frame_ratio(states))
    plain = BeraDefender(pol, None, replace(d.config, frame_fusion=False))
    plain.calibrate(scenes(120, 0))  # no instructions: the tower's part only
    plain.save(str(tmp_path / "plain"))
    with pytest.raises(ValueError, match="no fusion states"):
        BeraDefender.load(str(tmp_path / "plain"), pol, None, d.config)
    # one threshold over the tower and the fusion: a stricter level than the tower's alone
    assert d.frame.threshold(0.01, d.gate_layers) >= d.frame.threshold(0.01, d.frame_layers)


@pytest.mark.parametrize("seed", [0, 1])
def test_shifted_fusion_states_give_the_safe_action(fused, monkeypatch, seed):
    pol, d = fused
    clean = scenes(6, 70 + seed)
    instr = ["lift the cube"] * 6
    plain = BeraDefender(pol, None, replace(d.config, frame_fusion=False))
    plain.fbl, plain.afm, plain.frame = d.fbl, d.afm, d.frame
    base = plain.wrap(pol).predict(clean, instr)
    w = d.wrap(pol, safe_action=(0.25, -0.25))
    got = w.predict(clean, instr)
    fresh = np.flatnonzero(w.last_info["fallback"])
    assert len(fresh) <= 1  # clean frames: the gate stays shut on (nearly) all
    keep = [i for i in range(6) if i not in fresh]
    assert np.allclose(got[keep], base[keep], atol=1e-6)  # the fusion pass gives the policy's own action
    orig = pol.fusion_states
    shift = torch.zeros(6, 1, 1)
    shift[[2, 4]] = 50.0  # frames 2 and 4: the fusion's states moved, the tower's tokens untouched

    def moved(x):
        return {k: v + shift[: len(v)].to(v.dtype) for k, v in orig(x).items()}

    monkeypatch.setattr(pol, "fusion_states", moved)
    got = w.predict(clean, instr)
    info = w.last_info
    assert info["fallback"][[2, 4]].all() and np.allclose(got[[2, 4]], (0.25, -0.25))
    assert info["frame_alarm"][[2, 4]].all() and info["fallback_reason"][2] == REASON
    assert not info["erased"].any()


def test_frame_fusion_refuses_a_policy_without_a_fusion(fused):
    pol, d = fused

    class Bare:
        def predict(self, images, instructions):
            return np.zeros((len(images), 2), np.float32)

    with pytest.raises(ValueError, match="fusion states"):
        d.wrap(Bare())


def test_fusion_part_on_a_chunk_with_erasures_and_on_the_purified_frames(fused, monkeypatch):
    pol, d = fused
    imgs = np.concatenate([scenes(4, 80), scenes(2, 60, trigger=True)])
    instr = ["lift the cube"] * 6
    plain = BeraDefender(pol, None, replace(d.config, frame_gate=False, frame_fusion=False))
    plain.fbl, plain.afm, plain.frame = d.fbl, d.afm, d.frame
    ref = plain.wrap(pol)
    base = ref.predict(imgs, instr)
    assert ref.last_info["erased"][4:].all() and not ref.last_info["erased"][:4].any()
    assert not ref.last_info["fallback"].any()
    orig = pol.fusion_states
    # the unerased frames 0-3 go through the fusion together, the purified 4-5 in the second pass:
    # the states of frame 1 and of the purified frame 5 moved
    shifts = {4: torch.tensor([0.0, 50.0, 0.0, 0.0]), 2: torch.tensor([0.0, 50.0])}

    def moved(x):
        s = shifts[len(x)].view(-1, 1, 1)
        return {k: v + s.to(v.dtype) for k, v in orig(x).items()}

    monkeypatch.setattr(pol, "fusion_states", moved)
    monkeypatch.setattr(d, "frame_alarm", lambda features, over=1.0: np.zeros(len(next(iter(features.values()))), bool))
    w = d.wrap(pol, safe_action=(0.25, -0.25))
    got = w.predict(imgs, instr)
    info = w.last_info
    assert list(np.flatnonzero(info["fallback"])) == [1, 5]
    assert np.allclose(got[[1, 5]], (0.25, -0.25))
    assert info["fallback_reason"][1] == REASON and info["fallback_reason"][5] != REASON
    assert np.allclose(got[[0, 2, 3, 4]], base[[0, 2, 3, 4]], atol=1e-6)
    assert list(info["frame_alarm"]) == [False, True, False, False, False, False]
    assert list(info["frame_alarm_purified"]) == [False] * 5 + [True]


def test_each_part_at_its_own_alpha(fused):
    pol, d = fused
    each = BeraDefender(pol, None, replace(d.config, frame_joint=False))
    each.fbl, each.afm, each.frame = d.fbl, d.afm, d.frame
    feats = {0: torch.randn(5, 16, 32) * 3}
    states = {"fusion.cls": torch.randn(5, 1, 32) * 3, "fusion.patches": torch.randn(5, 16, 32) * 3}
    # the tower's part against the tower's own threshold (as without the fusion), the joint one stricter
    tower_only = d.frame.score(feats, [0]).numpy() / d.frame.threshold(0.01, (0,))
    assert np.allclose(each.frame_ratio(feats), tower_only, rtol=1e-5)
    assert (d.frame_ratio(feats) <= each.frame_ratio(feats) + 1e-6).all()
    fus = ("fusion.cls", "fusion.patches")
    assert np.allclose(each.frame_ratio(states), d.frame.score(states, list(fus)).numpy() / d.frame.threshold(0.01, fus), rtol=1e-5)
    assert each.name.endswith("-frame-fusion-each")
    with pytest.raises(ValueError, match="frame_joint"):
        BeraConfig(frame_joint=1)


def test_the_gate_fits_on_its_own_reference(fused, tmp_path):
    pol, d0 = fused
    d = BeraDefender(pol, None, d0.config)
    d.calibrate(scenes(40, 0), instructions=["lift the cube"] * 40, gate_reference=scenes(90, 5),
                gate_instructions=["lift the cube"] * 90)
    assert d.frame.oof.shape[0] == 90 and d.calibration["gate_frames"] == 90 and d.calibration["frames"] == 40
    assert d.gate_layers == d0.gate_layers
    d.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None)  # the gate's frame count is read from the record
    assert back.frame.oof.shape[0] == 90
    with pytest.raises(ValueError, match="gate_instructions"):
        BeraDefender(pol, None, d0.config).calibrate(scenes(40, 0), instructions=["lift the cube"] * 40,
                                                       gate_reference=scenes(20, 5))


def test_auto_fusion_reads_a_fusion_where_there_is_one_and_the_tower_alone_elsewhere(fused, tmp_path):
    pol, d = fused
    auto = replace(d.config, frame_fusion="auto")
    on = BeraDefender(pol, None, auto)
    on.calibrate(scenes(120, 0), instructions=["lift the cube"] * 120)
    assert on.reads_fusion and on.gate_layers == d.gate_layers  # a policy with a fusion: as frame_fusion=True
    states = {"fusion.cls": torch.randn(3, 1, 32), "fusion.patches": torch.randn(3, 16, 32)}
    assert np.allclose(on.frame_ratio(states), d.frame_ratio(states))
    off = BeraDefender(pol, None, auto)
    off.calibrate(scenes(120, 0))  # no instructions to fit the fusion's part on: the tower's blocks alone
    assert not off.reads_fusion and off.gate_layers == off.frame_layers
    with pytest.raises(ValueError, match="instructions"):  # True asks for them
        BeraDefender(pol, None, d.config).calibrate(scenes(8, 1))
    with pytest.raises(ValueError, match="'maybe'"):
        replace(auto, frame_fusion="maybe")
    timm = pytest.importorskip("timm")
    torch.manual_seed(0)
    vit = timm.create_model("vit_small_patch16_224", pretrained=False, img_size=32, patch_size=8, embed_dim=32,
                            depth=2, num_heads=2, num_classes=0).eval()

    def prep(images):  # (N, 32, 32, 3) uint8 -> (N, 3, 32, 32)
        return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0

    rng = np.random.default_rng(0)
    frames = rng.integers(90, 160, (60, 32, 32, 3)).astype(np.uint8)
    with pytest.raises(ValueError, match="fusion"):  # True still asks for a fusion the tower does not have
        BeraDefender(vit, None, replace(auto, frame_fusion=True), preprocess=prep).calibrate(frames)
    tower = BeraDefender(vit, None, auto, preprocess=prep)
    assert not tower.reads_fusion
    tower.calibrate(frames)  # no instructions, no fusion: the tower's blocks alone
    assert tower.gate_layers == tower.frame_layers and tower.frame.layers == tower.fbl_layers
    x = rng.integers(90, 160, (4, 32, 32, 3)).astype(np.uint8)
    x[2] = 255  # a frame unlike every clean one
    with torch.no_grad():
        alarm = tower.localize(tower.tap.run(prep(x), tower.run_layers, tower.afm.layers))["frame_alarm"]
    assert alarm.shape == (4,) and alarm[2]
    tower.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), vit, None, preprocess=prep)
    assert back.config.frame_fusion == "auto" and not back.reads_fusion
    feats = {l: torch.randn(2, 16, 32) for l in back.frame_layers}
    assert np.allclose(back.frame_ratio(feats), tower.frame_ratio(feats))


def _rounds_defender(gated, monkeypatch, rounds, ratios):
    """A gated defender erasing up to `rounds` times over frames 0-3 clean and 4-5 triggered, whose
    frame gate reads `ratios` (one list per gated pass, in turn) and whose FBL, on each purified
    pass, flags one token beside every mask so far on frame 4 and nothing new on frame 5.
    -> (defender, the first pass's localization (updated in place by each round), the batch size of
    each localization, the tokens each later round added)."""
    pol, d0 = gated
    d = BeraDefender(pol, None, replace(d0.config, erase_rounds=rounds))
    d.fbl, d.afm, d.frame = d0.fbl, d0.afm, d0.frame
    first, calls, extras = {}, [], []
    real = d._localize

    def localize(result, *a, **k):
        n = len(next(iter(result.features.values())))
        calls.append(n)
        if n == 6:
            first.update(real(result, *a, **k))
            return first
        again = first["backdoor"][4:4 + n].clone()  # (n, M): the purified frames 4 (and 5)
        extra = int(np.flatnonzero(~again[0].numpy())[0])
        again[0, extra] = True
        extras.append(extra)
        return {**real(result, *a, **k), "backdoor": again}

    turns = iter(ratios)
    monkeypatch.setattr(d, "_localize", localize)
    monkeypatch.setattr(d, "frame_ratio", lambda features: np.array(next(turns)))
    return d, first, calls, extras


def _run_rounds(d, pol):
    """(actions, last_info) of the wrapped defender on the six frames of :func:`_rounds_defender`."""
    imgs = np.concatenate([scenes(4, 50), scenes(2, 60, trigger=True)])
    w = d.wrap(pol, safe_action=(0.25, -0.25))
    return w.predict(imgs, ["lift the cube"] * 6), w.last_info


def _assert_erased(d, info, frame, token):
    g, ps = d.tap.grid[1], d.tap.patch_size
    r, c = divmod(token, g)
    assert info["pixel_mask"][frame, r * ps:(r + 1) * ps, c * ps:(c + 1) * ps].all() and info["I_backdoor"][frame, token]


@pytest.mark.parametrize("rounds", [1, 2])
def test_a_second_round_erases_what_the_first_left_where_the_recheck_opens(gated, monkeypatch, rounds):
    """erase_rounds=2: where the gate opens on a purified frame, FBL on that frame's own pass flags a
    token beside the first mask (frame 4) or nothing new (frame 5); frame 4 is erased again from its
    input and acts on that rebuild, which the gate then passes; frame 5 gets the safe action."""
    from bera.defense.frame import REASON_PURIFIED

    pol = gated[0]
    d, first, calls, extras = _rounds_defender(gated, monkeypatch, rounds, [[0.5] * 6, [3.0, 3.0], [0.5]])
    got, info = _run_rounds(d, pol)
    assert first["backdoor"][4:].any(dim=1).all() and not first["backdoor"][:4].any()  # round 1 erased the boards
    safe = [4, 5] if rounds == 1 else [5]
    assert list(np.flatnonzero(info["fallback"])) == safe and np.allclose(got[safe], (0.25, -0.25))
    assert all(info["fallback_reason"][i] == REASON_PURIFIED for i in safe)
    assert list(info["frame_alarm_purified"]) == [False] * 4 + [i in safe for i in (4, 5)]
    if rounds == 1:
        assert calls == [6] and "-rounds" not in d.name
        return
    assert calls == [6, 2] and d.name.endswith("-rounds2")
    _assert_erased(d, info, 4, extras[0])  # the new token is erased too
    assert np.allclose(got[4], pol.predict(info["purified"][4:5], ["lift the cube"]), atol=1e-5)  # acts on the rebuild


def test_a_third_round_erases_what_the_second_left(gated, monkeypatch):
    """erase_rounds=3 (the default): frame 4's second rebuild is still unlike the clean reference, so
    FBL on its own pass flags one more token; the union of all three masks is erased from the input
    and acted on, and that rebuild passes; frame 5 (nothing new after the first) gets the safe action."""
    from bera.defense.frame import REASON_PURIFIED

    pol = gated[0]
    d, first, calls, extras = _rounds_defender(gated, monkeypatch, 3, [[0.5] * 6, [3.0, 3.0], [3.0], [0.5]])
    got, info = _run_rounds(d, pol)
    assert calls == [6, 2, 1] and d.name.endswith("-rounds3") and len(set(extras)) == 2
    assert list(np.flatnonzero(info["fallback"])) == [5] and info["fallback_reason"][5] == REASON_PURIFIED
    for extra in extras:  # both later rounds' tokens are erased, with the first mask
        _assert_erased(d, info, 4, extra)
    assert first["backdoor"][4].sum() >= 3
    assert np.allclose(got[4], pol.predict(info["purified"][4:5], ["lift the cube"]), atol=1e-5)  # acts on the last rebuild


@pytest.mark.parametrize("bad", [0, 5, True, 1.5, "2"])
def test_erase_rounds_are_validated(bad):
    with pytest.raises(ValueError, match="erase_rounds"):
        BeraConfig(frame_gate=True, erase_rounds=bad)
    with pytest.raises(ValueError, match="frame_recheck"):
        BeraConfig(frame_gate=True, frame_recheck=False, erase_rounds=2)


def test_rule_sets_without_the_gate_drop_its_rounds():
    """bera-tokens / -previous / -paper over a calibration whose rules erase twice: the rounds go with the gate."""
    from bera.defense.registry import variant_config
    from bera.defense.rules import default_config

    base = replace(default_config(), erase_rounds=2)
    for name in ("bera-tokens", "bera-previous", "bera-paper"):
        c = variant_config(name, base)
        assert not c.frame_gate and c.erase_rounds == 1
    assert variant_config("bera", base).erase_rounds == 2

