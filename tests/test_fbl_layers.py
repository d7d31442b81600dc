"""FBL over several blocks: each block's scores normalized by its clean-token quantile, the token
score the largest of them; calibrated, saved and loaded like one block."""

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.erase import MAEConfig, Reconstructor
from bera.defense.fbl import FBLConfig
from tests.test_bera import PATCH, SIZE, scenes, small_policy


@pytest.fixture(scope="module")
def pair():
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    one = BeraDefender(pol, mae, BeraConfig(fbl=FBLConfig(layer=0)))
    two = BeraDefender(pol, mae, BeraConfig(fbl=FBLConfig(layer=0, extra_layers=(1,))))
    ref = scenes(80, 0)
    one.calibrate(ref)
    two.calibrate(ref)
    return pol, mae, one, two


def test_combined_score_is_the_largest_normalized_block_score(pair):
    pol, _, one, two = pair
    assert two.feature_layers == (0, 1, "final") and one.feature_layers == (0, "final")
    imgs = scenes(5, 3, trigger=True)
    with torch.no_grad():
        r = two.tap.run(pol.preprocess(imgs), two.feature_layers, ())
    combined = two.fbl.score_features(r.features)
    own = two.fbl.score(r.features[0]) / two.fbl.scale
    part = two.fbl.parts[1].score(r.features[1]) / two.fbl.parts[1].token_tau
    assert torch.allclose(combined, torch.maximum(own, part), rtol=1e-5)
    assert (combined >= own - 1e-6).all() and (combined >= part - 1e-6).all()
    # the single-block scores are untouched by the option
    assert torch.allclose(one.fbl.score_features(r.features), one.fbl.score(r.features[0]))
    # thresholds are refitted on the combined reference scores: about token_alpha of them exceed
    ref = two.fbl.ref_scores
    assert float((ref > two.fbl.token_tau).float().mean()) <= 2 * two.config.fbl.token_alpha + 1e-3


def test_multi_block_calibration_round_trips(pair, tmp_path):
    pol, mae, _, two = pair
    two.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, mae)
    imgs = scenes(4, 5, trigger=True)
    a, ia = two.purify(imgs)
    b, ib = back.purify(imgs)
    assert np.allclose(ia["scores"], ib["scores"], rtol=1e-5) and np.array_equal(ia["I_backdoor"], ib["I_backdoor"])
    assert back.fbl.token_tau == pytest.approx(two.fbl.token_tau)


def test_bad_extra_layers():
    with pytest.raises(ValueError, match="repeat a block"):
        FBLConfig(layer=0, extra_layers=(0,))
    with pytest.raises(ValueError, match="tuple of block numbers"):
        FBLConfig(extra_layers=("deep",))
    with pytest.raises(ValueError, match="not blocks"):
        BeraDefender(small_policy(), None, BeraConfig(fbl=FBLConfig(extra_layers=(9,))))


def test_extra_layers_all_means_every_other_block(tmp_path):
    pol = small_policy()
    d = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0, extra_layers="all")))
    assert d.config.fbl.extra_layers == tuple(range(1, d.tap.num_layers)) and d.fbl_layers[0] == 0
    d.calibrate(scenes(12, 1))
    d.save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None, BeraConfig(fbl=FBLConfig(layer=0, extra_layers="all")))
    assert sorted(back.fbl.parts) == list(range(1, d.tap.num_layers))
    with pytest.raises(ValueError, match="tuple of block numbers"):
        FBLConfig(extra_layers="every")


def two_block_fbl(gen, m: int = 9, d: int = 32, n: int = 300, peak_k: int = 1, noise: float = 0.01):
    """An FBL over blocks 0 and 1 with per-position statistics of synthetic tokens: each position
    varies in 6 directions, `noise` elsewhere -> (fbl, {layer: (its block FBL, draw(k) -> (k, m, d))})."""
    from bera.defense.fbl import FBL
    from bera.defense.moments import RunningMoments

    fbls = {}
    for layer in (0, 1):
        basis = torch.randn(m, 6, d, generator=gen)
        def draw(k, basis=basis):
            return torch.einsum("kmr,mrd->kmd", torch.randn(k, m, 6, generator=gen), basis) + noise * torch.randn(k, m, d, generator=gen)
        f = FBL(FBLConfig(layer=layer, per_position=True, peak_k=peak_k, cross_fit=0, extra_layers=(1,) if layer == 0 else ()))
        mom = RunningMoments(d, m)
        ref = draw(n)
        mom.update(ref)
        f.set_moments(mom)
        f.fit_reference(f.score(ref), None)
        fbls[layer] = (f, draw)
    fbls[0][0].attach({1: fbls[1][0]})
    return fbls[0][0], fbls


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bound_is_never_below_the_exact_score(seed):
    """FBL.bound_features: an upper bound of every combined score (clean-like, anomalous and
    far-out tokens, several blocks), tight on tokens off the reference, and None where
    there are no per-position precisions to cut."""
    from bera.defense.fbl import FBL
    from bera.defense.moments import RunningMoments

    gen = torch.Generator().manual_seed(seed)
    m, d = 9, 32
    main, fbls = two_block_fbl(gen, m, d)
    clean = {l: fbls[l][1](40) for l in (0, 1)}
    odd = {l: clean[l] + 3 * torch.randn(40, m, d, generator=gen) for l in (0, 1)}
    far = {l: 1e3 * torch.randn(4, m, d, generator=gen) for l in (0, 1)}
    for feats in (clean, odd, far):
        exact, bound = main.score_features(feats), main.bound_features(feats)
        assert bound.shape == exact.shape and bool((bound >= exact).all())
        each = main.bound_features(feats, per_block=True)  # (2, B, M): each block's own, normalized
        assert torch.equal(each.amax(0), bound)
        assert bool((each[0] >= main.score(feats[0]) / main.scale).all())
        assert bool((each[1] >= fbls[1][0].score(feats[1]) / fbls[1][0].token_tau).all())
    # tight on tokens off the reference (on these clean ones the noise directions' spread leaves
    # it a few times the score; the embedded default's bound certifies 99% of its clean frames)
    tight = main.bound_features(odd) / main.score_features(odd)
    assert float(tight.max()) < 1.2
    shared = FBL(FBLConfig(layer=0, per_position=False, cross_fit=0))
    mom = RunningMoments(d, 1)
    mom.update(clean[0])
    shared.set_moments(mom)
    shared.fit_reference(shared.score(clean[0]), None)
    assert shared.bound_features({0: clean[0]}) is None
    # one block without parts: its own raw scores, bounded the same way
    alone = fbls[1][0]
    assert bool((alone.bound_features({1: odd[1]}) >= alone.score_features({1: odd[1]})).all())


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("peak_k", [1, 3])
def test_exact_over_the_floor_gives_the_exact_masks(seed, peak_k):
    """bound.exact_over_floor scores exactly only the (block, position) pairs whose bound passes
    the token floor: its upper scores are the exact ones wherever those pass the floor (the very
    numbers), at or above them and at most the floor elsewhere, and FBL.anomalies_over_floor gives
    the exact masks or None (never other masks); None for a frame whose median opens the gate."""
    from bera.defense import bound

    gen = torch.Generator().manual_seed(seed)
    m, d = 16, 32
    main, fbls = two_block_fbl(gen, m, d, peak_k=peak_k, noise=0.1)  # (a milder spread than 0.01: the bound's float slack stays small)
    floor = main.hit_floor()
    clean = {l: fbls[l][1](12) for l in (0, 1)}
    spot = {l: clean[l].clone() for l in (0, 1)}  # one to three positions far out, one block or both
    for i in range(12):
        at = torch.randperm(m, generator=gen)[: 1 + i % 3]
        for l in ((0,), (1,), (0, 1))[i % 3]:
            spot[l][i, at] += (2 + i) * torch.randn(len(at), d, generator=gen)
    shifted = {l: clean[l] + 0.5 * torch.randn(12, m, d, generator=gen) for l in (0, 1)}  # every token off
    decided = 0
    for feats in (clean, spot, shifted):
        for rows in [slice(i, i + 1) for i in range(12)] + [slice(0, 12)]:  # one frame (P r) and twelve (r^T P)
            f = {l: v[rows] for l, v in feats.items()}
            upper = bound.exact_over_floor(main, f, main.bound_features(f, per_block=True))
            s = main.score_features(f)
            if upper is None:  # most pairs over the floor: the whole product is cheaper
                assert bool(((main.bound_features(f, per_block=True) > floor).any(1)).float().mean() > bound.EXACT_SHARE)
                continue
            over = s > floor
            assert torch.equal(upper > floor, over)
            assert torch.equal(upper[over], s[over])
            assert bool((upper >= s).all()) and bool((upper[~over] <= floor).all())
            anom = main.anomalies_over_floor(upper)
            if anom is not None:
                decided += 1
                assert torch.equal(anom, main.anomalies(s))
                assert torch.equal(main.may_hit(upper), main.may_hit(s))
    assert decided >= 3  # (frames with hits decided: the policy test below)
    with pytest.MonkeyPatch.context() as mp:  # every pair scored: the shifted frames' upper scores, whose median may open the gate
        mp.setattr(bound, "EXACT_SHARE", 1.0)
        upper = bound.exact_over_floor(main, shifted, main.bound_features(shifted, per_block=True))
        assert upper is not None and main.anomalies_over_floor(upper) is None
    assert bound.exact_over_floor(main, spot, torch.full((2, 12, m), float("nan"))) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_frame_whose_median_opens_the_gate_is_decided_by_its_peak(seed):
    """FBL.anomalies_over_floor on frames whose every token is lifted a little (the exact median
    over the median gate, as a triggered frame's) and a few positions far out: where the peak gate
    is open and the ratio level stays under the token threshold the exact masks are given without
    the scores under the floor; where the level may pass it, None. Never other masks."""
    from bera.defense import bound

    gen = torch.Generator().manual_seed(seed)
    m, d = 16, 32
    main, fbls = two_block_fbl(gen, m, d, peak_k=1, noise=0.1)
    # thresholds in the embedded default's order (peak < token; a median gate far under the level's
    # 1 / ratio of the token threshold) with the median gate under these frames' medians
    main.token_tau, main.peak_tau, main.frame_tau = 8.0, 4.0, 0.3
    floor = main.hit_floor()
    opened = undecided = 0
    for lift in (0.01, 0.04, 0.16, 0.32, 0.64, 1.28):
        for i in range(8):
            feats = {l: fbls[l][1](1) for l in (0, 1)}
            at = torch.randperm(m, generator=gen)[:2]
            for l in (0, 1):
                feats[l] = feats[l] + lift * torch.randn(1, m, d, generator=gen)
                feats[l][0, at] += 6 * torch.randn(2, d, generator=gen)
            s = main.score_features(feats)
            with pytest.MonkeyPatch.context() as mp:  # every pair scored, the bound kept where it is under the floor
                mp.setattr(bound, "EXACT_SHARE", 1.0)
                upper = bound.exact_over_floor(main, feats, main.bound_features(feats, per_block=True))
            anom = main.anomalies_over_floor(upper)
            if anom is None:
                undecided += 1
                assert bool((main.config.ratio * upper.median(dim=1).values > main.token_tau).any())
                continue
            assert torch.equal(anom, main.anomalies(s))
            if bool((s.median(dim=1).values > main.frame_tau).all()) and bool((s > floor).any()):
                opened += 1
    assert opened >= 3 and undecided >= 1  # (both branches reached on every seed)


def test_bound_shortcut_gives_the_exact_paths_actions_and_info():
    """DefendedPolicy with the default rules (per-position FBL over every block): chunks the
    bound finds clean take the shortcut with deferred exact scores; the actions and every
    last_info entry equal the general path's, on clean and triggered frames alike."""
    from bera.defense.fail_closed import Deferred
    from bera.defense.rules import default_config

    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    d = BeraDefender(pol, mae, default_config())
    d.calibrate(scenes(120, 0), instructions=["lift the cube"] * 120)  # (the default's probe reads the policy's actions)
    frames = np.concatenate([scenes(8, 7), scenes(8, 8, trigger=True)])
    with torch.no_grad():
        res = d.tap.run(pol.preprocess(frames), d.feature_layers, d.afm.layers)
    hits = d.fbl.may_hit(d.fbl.score_features(res.features)).numpy()
    deferred = ["empty" in d.localize(type(res)(output=res.output[i:i + 1], features={k: v[i:i + 1] for k, v in res.features.items()},
                                                num_prefix=res.num_prefix, grid=res.grid, pooled=res.pooled[i:i + 1],
                                                attn_fn=lambda layer, i=i: res.attention(layer)[i:i + 1]),
                                      deferred=True) for i in range(len(frames))]  # the clean shortcut taken
    assert any(deferred[:8])  # the bound's shortcut is taken on clean frames
    assert not any(x and h for x, h in zip(deferred, hits))  # never where the exact scores could flag a token
    over = 0  # triggered frames scored exactly only where a bound passes the floor: the whole path's masks
    for i in range(8, len(frames)):
        one = type(res)(output=res.output[i:i + 1], features={k: v[i:i + 1] for k, v in res.features.items()},
                        num_prefix=res.num_prefix, grid=res.grid, pooled=res.pooled[i:i + 1],
                        attn_fn=lambda layer, i=i: res.attention(layer)[i:i + 1])
        loc, whole = d.localize(one, deferred=True), d.localize(one)
        assert all(torch.equal(loc[k], whole[k]) for k in ("anom", "filter", "backdoor"))
        over += isinstance(loc["scores"], Deferred) and bool(loc["backdoor"].any())
    assert over >= 1
    fast, general = d.wrap(pol, safe_action=(0.0, 0.0)), d.wrap(pol, safe_action=(0.0, 0.0))  # (the frame gate's)
    general.fast_clean = False
    for k in (1, 4):
        for i in range(0, len(frames), k):
            instr = ["lift the cube"] * len(frames[i:i + k])
            a, b = fast.predict(frames[i:i + k], instr), general.predict(frames[i:i + k], instr)
            assert np.array_equal(a, b)
            x, y = fast.last_info, general.last_info
            assert sorted(x) == sorted(y)
            for key in y:
                u, v = np.asarray(x[key]), np.asarray(y[key])
                assert u.shape == v.shape and u.dtype == v.dtype, key
                assert np.array_equal(u, v, equal_nan=v.dtype.kind == "f"), key
    # several chunks in one call: each chunk's deferred scores are its own frames'
    instr = ["lift the cube"] * len(frames)
    a, b = fast.predict(frames, instr, batch_size=3), general.predict(frames, instr, batch_size=3)
    assert np.array_equal(a, b)
    assert np.array_equal(fast.last_info["scores"], general.last_info["scores"])
    assert np.array_equal(fast.last_info["frame_score"], general.last_info["frame_score"])
    # a chunk where the bound leaves one clean frame unsure: only that frame is scored exactly,
    # and the chunk still takes the shortcut; a chunk holding a flagged frame is scored whole
    def chunk(rows):
        rows = torch.as_tensor(rows)
        return type(res)(output=res.output[rows], features={k: v[rows] for k, v in res.features.items()},
                         num_prefix=res.num_prefix, grid=res.grid, pooled=res.pooled[rows],
                         attn_fn=lambda layer: res.attention(layer)[rows])
    sure = [i for i in range(8) if deferred[i]]
    assert len(sure) >= 2
    bound, exact, sizes = d.fbl.bound_features, d.fbl.score_features, []
    d.fbl.bound_features = lambda f, per_block=False: (lambda u: torch.cat([u[:, :1] + 1e6, u[:, 1:]], 1))(
        bound(f, per_block=True))  # looser: still a bound
    d.fbl.score_features = lambda f: (sizes.append(len(next(iter(f.values())))), exact(f))[1]
    try:
        loc = d.localize(chunk(sure[:3]), deferred=True)
        assert isinstance(loc["scores"], Deferred) and sizes == [1]
        assert torch.equal(loc["scores"].value(), exact(chunk(sure[:3]).features))
        flagged = [i for i in range(len(frames)) if hits[i]]
        assert flagged  # the triggered frames
        sizes.clear()
        loc = d.localize(chunk([sure[0], flagged[0]]), deferred=True)  # (exact over the floor, or whole)
        assert "empty" not in loc and loc["backdoor"][1].any()
        whole = d.localize(chunk([sure[0], flagged[0]]))
        assert all(torch.equal(loc[k], whole[k]) for k in ("anom", "filter", "backdoor"))
        got = loc["scores"].value() if isinstance(loc["scores"], Deferred) else loc["scores"]
        assert torch.equal(got, whole["scores"])
        rows = sure[:3] + flagged[:1]
        instr = ["lift the cube"] * len(rows)
        a, b = fast.predict(frames[rows], instr), general.predict(frames[rows], instr)
        assert np.array_equal(a, b) and np.array_equal(fast.last_info["scores"], general.last_info["scores"])
    finally:
        del d.fbl.bound_features, d.fbl.score_features
    # a bound that raises fails closed like any other stage (never the unfiltered action)
    def broken(features, per_block=False):
        raise RuntimeError("bound broke")
    d.fbl.bound_features = broken
    try:
        held = d.wrap(pol, safe_action=np.zeros(2, np.float32))
        assert np.array_equal(held.predict(frames[:1], ["lift the cube"]), np.zeros((1, 2), np.float32))
        assert held.last_info["fallback"].all() and "bound broke" in held.last_info["fallback_reason"][0]
    finally:
        del d.fbl.bound_features
