import math
import numpy as np
import pytest
import torch
from sklearn.mixture import GaussianMixture

from bera.defense.afm import AFM, AFMConfig, fit_gmm_1d, saliency
from bera.defense.fbl import FBL, FBLConfig
from bera.defense.moments import RunningMoments


def test_streaming_moments_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 16, 5)) @ rng.normal(size=(5, 5))
    m = RunningMoments(5)
    for chunk in np.array_split(x, 4):
        m.update(torch.from_numpy(chunk))
    mu, prec = m.finish(eps=1e-3)
    flat = x.reshape(-1, 5)
    assert np.allclose(mu[0], flat.mean(0))
    assert np.allclose(np.linalg.inv(prec[0]), np.cov(flat.T) + 1e-3 * np.eye(5))


def test_mahalanobis_scores_and_thresholds():
    torch.manual_seed(0)
    ref = torch.randn(200, 16, 8)
    f = FBL(FBLConfig(rule="paper", alpha=0.05))
    f.fit_moments([ref[:100], ref[100:]])
    f.fit_thresholds([f.score(ref)])
    s = f.score(ref)
    assert (s > f.tau).float().mean().item() == pytest.approx(0.05, abs=0.01)
    test = torch.randn(3, 16, 8)
    test[1, 5] += 8.0  # one outlying token
    an = f.anomalies(f.score(test))
    assert an[1, 5] and an.shape == (3, 16)
    chi = FBL(FBLConfig(rule="paper", threshold="chi2", alpha=0.01))
    chi.fit_moments([ref])
    chi.fit_thresholds([chi.score(ref)])
    assert chi.tau == pytest.approx(20.09, abs=0.05)  # chi2(8) 99% quantile


def test_gated_rule_flags_only_the_outlying_region():
    torch.manual_seed(1)
    ref = torch.randn(300, 16, 8)
    f = FBL(FBLConfig(rule="gated", ratio=3.0, frame_alpha=0.01))
    f.fit_moments([ref])
    f.fit_thresholds([f.score(ref)])
    clean = torch.randn(50, 16, 8)
    assert f.anomalies(f.score(clean)).any(1).float().mean() <= 0.1
    trig = torch.randn(4, 16, 8) * 1.6  # the whole frame shifts ...
    trig[:, :2] += 12.0  # ... and the trigger tokens shift most
    an = f.anomalies(f.score(trig))
    assert an[:, :2].all() and not an[:, 2:].any()


def test_peak_gate_catches_a_compact_trigger_the_median_misses():
    torch.manual_seed(2)
    ref = torch.randn(400, 16, 8)
    trig = torch.randn(6, 16, 8)  # the frame as a whole is clean-like (median unmoved) ...
    trig[:, :3] += 12.0  # ... but three tokens sit far outside the reference
    clean = torch.randn(200, 16, 8)
    flagged = {}
    for peak_alpha in (0.0, 1e-3):
        f = FBL(FBLConfig(rule="gated", ratio=3.0, peak_k=3, peak_alpha=peak_alpha))
        f.fit_moments([ref])
        f.fit_thresholds([f.score(ref)])
        flagged[peak_alpha] = f.anomalies(f.score(trig))
        assert f.anomalies(f.score(clean)).any(1).float().mean() <= 0.02  # no clean frame gained
    assert not flagged[0.0].any()  # the median gate alone stays shut
    assert flagged[1e-3][:, :3].all() and not flagged[1e-3][:, 3:].any()
    with pytest.raises(ValueError, match="peak_k"):
        FBLConfig(peak_k=0)
    with pytest.raises(ValueError, match="peak_alpha"):
        FBLConfig(peak_alpha=1.0)


def test_frame_alpha_zero_turns_the_median_gate_off():
    """A frame whose median is high (the median gate opens it) with one token just over the token
    level is flagged with the median gate and not without it; a compact trigger the peak gate
    opens is flagged either way. The JSON state carries no infinite level."""
    import json

    torch.manual_seed(3)
    ref = torch.randn(400, 16, 8)
    got = {}
    for fa in (0.01, 0.0):
        f = FBL(FBLConfig(rule="gated", ratio=2.0, peak_k=3, frame_alpha=fa))
        f.fit_moments([ref])
        f.fit_thresholds([f.score(ref)])
        level = FBL(FBLConfig(rule="gated", frame_alpha=0.01))
        level.fit_moments([ref])
        level.fit_thresholds([level.score(ref)])
        med = 1.2 * level.frame_tau  # over the median gate, under the peak gate
        assert med < f.peak_tau
        lone = torch.full((5, 16), med)  # scores: the whole frame a little off ...
        lone[:, 4] = 1.5 * max(f.token_tau, 2 * med)  # ... and one token over the token level
        trig = torch.full((5, 16), float(f.score(ref).median()))
        trig[:, :3] = 10 * f.peak_tau  # three tokens far out: the peak gate
        got[fa] = f.anomalies(lone), f.anomalies(trig)
        assert torch.equal(f.may_hit(lone), got[fa][0].any(1))
        assert torch.equal(f.may_hit(trig), got[fa][1].any(1))
        json.dumps(f.state()[1], allow_nan=False)
    assert got[0.01][0][:, 4].all() and not got[0.01][0][:, 5:].any()  # the median gate opens them
    assert not got[0.0][0].any()
    for fa in got:
        assert got[fa][1][:, :3].all() and not got[fa][1][:, 3:].any()
    with pytest.raises(ValueError, match="no frame gate"):
        FBLConfig(frame_alpha=0.0, peak_alpha=0.0)
    with pytest.raises(ValueError, match="frame_alpha"):
        FBLConfig(frame_alpha=-0.1)


def test_peak_margin_raises_the_peak_level():
    """The peak gate's level is peak_margin x the clean quantile: a frame whose 3rd-largest score
    lies between the two is opened at margin 1 and not at 1.5; one far above is opened by both."""
    torch.manual_seed(4)
    ref = torch.randn(400, 16, 8)
    got, levels = {}, {}
    for margin in (1.0, 1.5):
        f = FBL(FBLConfig(rule="gated", frame_alpha=0.0, peak_k=3, token_alpha=0.05, peak_margin=margin))
        f.fit_moments([ref])
        f.fit_thresholds([f.score(ref)])
        levels[margin] = f.peak_tau
        if margin == 1.0:
            med = float(f.score(ref).median())
            near = torch.full((2, 16), med)
            assert f.token_tau < 1.2 * f.peak_tau and 2 * med < 1.2 * f.peak_tau
            near[:, :3] = 1.2 * f.peak_tau  # past the quantile (and the token level), under 1.5 x it
            far = torch.full((2, 16), med)
            far[:, :3] = 10 * f.peak_tau
        got[margin] = f.anomalies(near), f.anomalies(far)
    assert levels[1.5] == pytest.approx(1.5 * levels[1.0])
    assert got[1.0][0][:, :3].all() and not got[1.5][0].any()
    assert got[1.0][1][:, :3].all() and got[1.5][1][:, :3].all()
    for bad in (0.5, True, "2"):
        with pytest.raises(ValueError, match="peak_margin"):
            FBLConfig(peak_margin=bad)


def test_peak_blobs_keep_the_blobs_holding_a_peak():
    from bera.defense.fbl import peak_blobs

    mask = torch.zeros(3, 16, dtype=torch.bool)  # a 4 x 4 grid
    mask[:, [0, 1, 5]] = True  # a blob in the top-left corner (0, 1 and the diagonal 5)
    mask[:, 15] = True  # a lone token in the far corner
    peaks = torch.zeros(3, 16, dtype=torch.bool)
    peaks[0, 0] = True  # frame 0: the peak is in the blob -> the lone token goes
    peaks[1, 15] = True  # frame 1: the peak is the lone token -> the blob goes
    out = peak_blobs(mask, peaks)  # frame 2: no peak at all -> its mask is kept
    assert out[0].nonzero().flatten().tolist() == [0, 1, 5]
    assert out[1].nonzero().flatten().tolist() == [15]
    assert torch.equal(out[2], mask[2])
    peaks[0, 3] = True  # a peak outside the mask seeds nothing
    assert torch.equal(peak_blobs(mask, peaks)[0], out[0])
    with pytest.raises(ValueError, match="square"):
        peak_blobs(torch.ones(1, 12, dtype=torch.bool), torch.ones(1, 12, dtype=torch.bool))
    with pytest.raises(ValueError, match="peak_components"):
        FBLConfig(peak_components=True, peak_alpha=0.0)


def test_per_position_statistics():
    torch.manual_seed(2)
    ref = torch.randn(400, 4, 3) + torch.arange(4).view(1, 4, 1) * 5.0  # each position its own mean
    f = FBL(FBLConfig(rule="paper", per_position=True))
    f.fit_moments([ref])
    f.fit_thresholds([f.score(ref)])
    assert f.mu.shape == (4, 3) and f.prec.shape == (4, 3, 3)
    swapped = ref[:1, [1, 0, 2, 3]]  # position 0 looks like position 1
    an = f.anomalies(f.score(swapped))
    assert an[0, 0] and an[0, 1]


def test_gmm_matches_sklearn_on_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    x = np.concatenate([rng.normal(c, 0.3, 12) for c in centres])
    ours = fit_gmm_1d(torch.from_numpy(x)[None], k=6)
    sk = GaussianMixture(6, random_state=0).fit(x[:, None])
    assert np.allclose(np.sort(ours.means[0].numpy()), np.sort(sk.means_.ravel()), atol=0.05)
    # same partition (up to label names)
    a, b = ours.labels[0].numpy(), sk.predict(x[:, None])
    assert all(len(set(b[a == k])) == 1 for k in set(a))
    top = ours.top_cluster()[0].numpy()
    assert np.array_equal(top, x > 22.0)


def test_gmm_log_likelihood_no_worse_than_sklearn_on_random_data():
    """36 values, K = 6 (the AFM setting): our deterministic start matches sklearn's k-means init
    on average and never fall far behind (same variance floor for both; without it single-point
    components make the maximum unbounded)."""
    rng = np.random.default_rng(1)
    diffs = []
    for trial in range(40):
        x = rng.gamma(2.0, 1.0, size=36) * rng.uniform(0.5, 2.0)
        ours = fit_gmm_1d(torch.from_numpy(x)[None], k=6, var_floor=1e-2).log_likelihood.item()
        sk = GaussianMixture(6, random_state=trial, max_iter=300, reg_covar=1e-2 * x.var()).fit(x[:, None]).score(x[:, None])
        diffs.append(ours - sk)
    assert np.mean(diffs) >= 0.0 and min(diffs) > -0.05, (np.mean(diffs), min(diffs))


def test_gmm_batched_deterministic_and_degenerate():
    torch.manual_seed(0)
    v = torch.rand(5, 36)
    a, b = fit_gmm_1d(v), fit_gmm_1d(v)
    assert torch.equal(a.labels, b.labels)
    one = fit_gmm_1d(v[2:3])
    assert torch.equal(one.labels[0], a.labels[2])  # batching does not change a fit
    const = fit_gmm_1d(torch.full((2, 36), 0.3))
    assert torch.isfinite(const.log_likelihood).all()
    few = fit_gmm_1d(torch.tensor([[0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0]]), k=6)
    assert torch.isfinite(few.means).all()
    tiny = fit_gmm_1d(torch.tensor([[0.1, 0.9]]), k=6)  # fewer values than K
    assert tiny.means.shape == (1, 2)


def test_saliency_and_afm_filter():
    attn = torch.full((2, 2, 5, 5), 0.2)
    attn[0, :, :, 3] = 0.6  # token 3 (image token 2 with one prefix token) draws attention
    attn[0, :, :, [0, 1, 2, 4]] = 0.1
    v = saliency(attn, num_prefix=1)
    assert v.shape == (2, 4) and v[0].argmax().item() == 2
    a = AFM(AFMConfig(layers=(0,), k=2, sink_norm="none", select="top"), depth=1)
    filt = a.filter(v[None])
    assert filt[0].tolist() == [False, False, True, False]
    with pytest.raises(RuntimeError, match="calibration"):
        AFM(AFMConfig(layers=(0,)), depth=1).filter(v[None])


def test_config_errors():
    with pytest.raises(ValueError, match="rule"):
        FBLConfig(rule="magic")
    with pytest.raises(ValueError, match="alpha"):
        FBLConfig(alpha=1.5)
    with pytest.raises(ValueError, match="k >= 2"):
        AFMConfig(k=1)
    with pytest.raises(ValueError, match="out of range"):
        AFMConfig(layers=(9,)).resolve_layers(6)
    with pytest.raises(ValueError, match="needs sink_norm"):
        AFMConfig(select="above_clean", sink_norm="none")
    assert AFMConfig(layers=None).resolve_layers(6) == (3, 4, 5) and AFMConfig(layers="all").resolve_layers(4) == (0, 1, 2, 3)
    assert AFMConfig().resolve_layers(6) == (0, 1)


def test_above_clean_selection():
    torch.manual_seed(0)
    a = AFM(AFMConfig(layers="all", k=3, above=2.0), depth=1)
    a.fit([torch.ones(1, 10, 8)])  # clean: every position draws saliency 1
    sal = torch.ones(1, 2, 8)
    sal[0, 0, 3] = 5.0  # frame 0: token 3 draws five times its clean attention
    filt = a.filter(sal)
    assert filt[0].tolist() == [False, False, False, True, False, False, False, False]
    assert not filt[1].any()  # a frame like the clean ones gives nothing


def test_blob_rel_drops_weak_blobs_away_from_the_strongest():
    torch.manual_seed(0)
    ref = torch.rand(200, 16)  # clean scores in [0, 1): every level below 1
    scores = torch.zeros(2, 16)  # a 4 x 4 grid; median 0
    scores[:, [0, 1, 5]] = 100.0  # the trigger's blob
    scores[:, 15] = 3.0  # a weaker lone token in the far corner (above the token level)
    scores[1, 15] = 60.0  # frame 1: it is strong too -> kept

    def fbl(**kw):
        f = FBL(FBLConfig(**kw))
        f.mu = torch.zeros(1, 2)
        f.fit_thresholds([ref])
        return f

    both = fbl().anomalies(scores)
    assert both[0].nonzero().flatten().tolist() == [0, 1, 5, 15]
    rel = fbl(blob_rel=0.25).anomalies(scores)
    assert rel[0].nonzero().flatten().tolist() == [0, 1, 5]  # 3 < 25: the weak blob goes
    assert rel[1].nonzero().flatten().tolist() == [0, 1, 5, 15]  # 60 >= 25: kept
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ValueError, match="blob_rel"):
            FBLConfig(blob_rel=bad)


@pytest.mark.parametrize("per_position", [False, True])
@pytest.mark.parametrize("frames", [1, 4, 9])
def test_scores_are_the_squared_mahalanobis_distance(per_position, frames):
    """FBL.score (a whitening linear layer when the statistics are shared, a batched matmul per
    position, read as P r for a few frames and as r^T P for more: fbl.FEW_FRAMES) equals
    (x - mu)^T prec (x - mu) computed in float64, to float32 rounding; and it follows a replaced
    prec (the cached whitening is remade)."""
    torch.manual_seed(3)
    ref = torch.randn(300, 6, 5) * torch.tensor([1.0, 2.0, 0.5, 3.0, 1.0]) + 0.3
    f = FBL(FBLConfig(rule="paper", per_position=per_position))
    f.fit_moments([ref])
    x = torch.randn(frames, 6, 5) * 2
    for _ in range(2):
        mu = f.mu.double() if per_position else f.mu[0].double()
        prec = f.prec.double() if per_position else f.prec[0].double()
        d = x.double() - mu
        want = torch.einsum("bmi,mij,bmj->bm", d, prec, d) if per_position else torch.einsum("bmi,ij,bmj->bm", d, prec, d)
        got = f.score(x)
        assert got.dtype == torch.float32 and got.shape == (frames, 6)
        assert torch.allclose(got.double(), want, rtol=1e-4, atol=1e-4)
        f.prec = f.prec * 2.0  # a new precision: the scores double


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("frames", [2, 6])  # 2 x 64 tokens: the Python fill; 6 x 64: the pooling one
def test_peak_blobs_equal_a_flood_fill(seed, frames):
    """peak_blobs keeps exactly what an 8-connected flood fill from the peaks through the mask
    keeps, frame by frame, on random masks."""
    from collections import deque

    from bera.defense.fbl import peak_blobs

    rng = np.random.default_rng(seed)
    g = 8
    mask = torch.from_numpy(rng.random((frames, g * g)) < 0.35)
    peaks = torch.from_numpy(rng.random((frames, g * g)) < 0.08)
    got = peak_blobs(mask, peaks).numpy()
    for f in range(frames):
        mk, pk = mask[f].numpy().reshape(g, g), (mask[f] & peaks[f]).numpy().reshape(g, g)
        if not pk.any():
            assert np.array_equal(got[f], mask[f].numpy())
            continue
        seen = pk.copy()
        todo = deque(zip(*np.nonzero(pk)))
        while todo:
            r, c = todo.popleft()
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if 0 <= rr < g and 0 <= cc < g and mk[rr, cc] and not seen[rr, cc]:
                        seen[rr, cc] = True
                        todo.append((rr, cc))
        assert np.array_equal(got[f].reshape(g, g), seen)


@pytest.mark.parametrize("seed", range(3))
def test_gated_rule_equals_its_definition(seed):
    """FBL.anomalies (fused ops: kthvalue for the k-th largest, one threshold for token_tau and
    ratio x median) flags exactly the definition: gate = median > frame_tau or the peak_k-th
    largest > peak_tau; hit = gate, over token_tau and over ratio x median; blob_rel keeps the
    blobs reaching that share of the frame's top hit. Ties and small grids included."""
    from bera.defense.fbl import peak_blobs

    torch.manual_seed(seed)
    ref = torch.randn(300, 16, 4)
    for cfg in (dict(peak_alpha=0.05, blob_rel=0.0), dict(peak_alpha=0.05, blob_rel=0.5), dict(peak_alpha=0.0, blob_rel=0.25),
                dict(peak_alpha=0.05, blob_rel=0.25, frame_alpha=0.0)):
        f = FBL(FBLConfig(rule="gated", token_alpha=0.05, **{"frame_alpha": 0.3, **cfg}))
        f.fit_moments([ref])
        f.fit_thresholds([f.score(ref)])
        x = torch.randn(40, 16, 4) * torch.linspace(0.5, 3, 40).view(40, 1, 1)
        s = f.score(x).round(decimals=0)  # ties
        med = s.median(dim=1).values[:, None]
        gate = med > f.frame_tau
        if f.config.peak_alpha > 0:
            gate = gate | (torch.topk(s, f.config.peak_k, dim=1).values[:, -1:] > f.peak_tau)
        want = gate & (s > f.token_tau) & (s > f.config.ratio * med)
        if f.config.blob_rel > 0 and want.any():
            top = torch.where(want, s, torch.zeros_like(s)).amax(dim=1, keepdim=True)
            want = peak_blobs(want, s >= f.config.blob_rel * top)
        got = f.anomalies(s)
        assert torch.equal(got, want), cfg
        assert want.any() and not want.all()


def test_shared_covariance_keeps_each_positions_mean_and_pools_the_spread():
    """FBLConfig.shared_cov: per-position means, one covariance of the deviations from them
    (pooled over positions, n - P degrees of freedom); its scores are that Mahalanobis distance;
    without per_position it is refused."""
    torch.manual_seed(4)
    ref = torch.randn(500, 4, 3) * torch.tensor([1.0, 2.0, 0.5]) + torch.arange(4).view(1, 4, 1) * 5.0
    f = FBL(FBLConfig(rule="paper", per_position=True, shared_cov=True, eps=1e-6))
    f.fit_moments([ref[:200], ref[200:]])
    assert f.mu.shape == (4, 3) and f.prec.shape == (1, 3, 3)
    x = ref.double()
    dev = (x - x.mean(0, keepdim=True)).reshape(-1, 3)
    cov = dev.T @ dev / (len(dev) - 4) + 1e-6 * torch.eye(3, dtype=torch.float64)
    assert torch.allclose(f.mu.double(), x.mean(0), atol=1e-5)
    assert torch.allclose(torch.linalg.inv(f.prec[0].double()), cov, rtol=1e-4, atol=1e-5)
    t = torch.randn(2, 4, 3) + torch.arange(4).view(1, 4, 1) * 5.0
    d = t.double() - x.mean(0)
    want = torch.einsum("bmi,ij,bmj->bm", d, torch.linalg.inv(cov), d)
    assert torch.allclose(f.score(t).double(), want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="shared_cov"):
        FBLConfig(shared_cov=True)



@pytest.mark.parametrize("rule,peak_alpha,frame_alpha", [("paper", 0.0, 0.01), ("gated", 0.0, 0.01), ("gated", 1e-3, 0.0),
                                                         ("gated", 1e-3, 0.01)])
def test_clean_test_in_python_equals_may_hit(rule, peak_alpha, frame_alpha):
    """FBL.may_hit_sorted (a closed-loop step's clean test, in Python) must answer as
    may_hit(...).any() frame by frame: random frames, and frames whose scores sit exactly on a
    level (in float32) or just beside it."""
    torch.manual_seed(5)
    ref = torch.randn(300, 16, 8)
    f = FBL(FBLConfig(rule=rule, ratio=2.0, peak_k=3, peak_alpha=peak_alpha, frame_alpha=frame_alpha))
    f.fit_moments([ref])
    f.fit_thresholds([f.score(ref)])
    frames = [f.score(torch.randn(40, 16, 8) * s) for s in (0.8, 1.0, 1.5)]
    levels = [lv for lv in (f.hit_floor(), f.frame_tau, f.peak_tau) if math.isfinite(lv)]
    for lv in levels:  # on a level, one float32 step over it, one under
        for nxt in (0.0, math.inf, -math.inf):
            v = float(np.nextafter(np.float32(lv), np.float32(nxt))) if nxt else float(np.float32(lv))
            on = torch.full((6, 16), v)
            on[1:, :4] = 2 * v
            on[2, :] = v
            on[3, 8:] = 0.5 * v
            frames.append(on)
    seen = set()
    for s in frames:
        want = f.may_hit(s)
        for i in range(len(s)):
            got = f.may_hit_sorted([sorted(s[i].tolist())])
            assert got == bool(want[i])
            seen.add(got)
    assert seen == {True, False}  # both answers met


def test_low_rank_precision_keeps_the_leading_directions_and_the_expected_score():
    """FBLConfig.rank: each position's precision keeps its `rank` largest eigenvalues exactly,
    the rest share one value with tr(P_k Sigma) = d kept; the factored score equals
    (x - mu)^T P_k (x - mu) per position; bad ranks are refused naming the value."""
    from bera.defense.moments import low_rank_precision

    torch.manual_seed(1)
    d, m = 8, 4
    mix = torch.randn(m, d, d) * torch.linspace(0.1, 2.0, d)  # per position, a spread of variances
    ref = torch.einsum("bmi,mij->bmj", torch.randn(600, m, d), mix)
    full = FBL(FBLConfig(rule="gated", per_position=True))
    full.fit_moments([ref])
    cov = torch.linalg.inv(full.prec.double()).numpy()
    for k in (1, 3, d - 1):
        low = FBL(FBLConfig(rule="gated", per_position=True, rank=k))
        low.fit_moments([ref])
        pk = low.prec.double().numpy()
        want_top = np.linalg.eigvalsh(full.prec.double().numpy())[:, -k:]
        assert np.allclose(np.linalg.eigvalsh(pk)[:, -k:], want_top, rtol=1e-4)
        assert np.allclose(np.einsum("pij,pji->p", pk, cov), d, rtol=1e-3)  # expected score kept
        x = torch.einsum("bmi,mij->bmj", torch.randn(50, m, d), mix) * 1.5
        diff = (x - low.mu).double()
        want = torch.einsum("bmi,mij,bmj->bm", diff, low.prec.double(), diff)
        assert torch.allclose(low.score(x).double(), want, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="rank must be in"):
        low_rank_precision(full.prec.double().numpy(), d)
    with pytest.raises(ValueError, match="rank"):
        FBLConfig(rank=-1)
    with pytest.raises(ValueError, match="per_position"):
        FBLConfig(rank=4)
    with pytest.raises(ValueError, match="per_position"):
        FBLConfig(rank=4, per_position=True, shared_cov=True)


def test_per_position_precisions_are_stored_as_one_triangle_and_load_back_exactly(tmp_path):
    """A per-position calibration stores each precision's upper triangle (half the bytes); loaded
    back it is the very tensor the calibration scored with, and a bad packed shape is refused."""
    from safetensors.torch import load_file

    from bera.defense.bera import BeraConfig, BeraDefender
    from bera.defense.moments import pack_precision, unpack_precision
    from tests.test_bera import scenes, small_policy

    pol = small_policy(2)
    d = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0, per_position=True, peak_k=1, extra_layers=(1,))))
    d.calibrate(scenes(12, 3))
    d.save(str(tmp_path))
    stored = load_file(str(tmp_path / "calibration.safetensors"))
    m, w = d.fbl.mu.shape
    assert stored["fbl.0.prec"].shape == (m, w * (w + 1) // 2) and stored["fbl.0/global.prec"].shape == (1, w, w)
    back = BeraDefender.load(str(tmp_path), pol, None)
    assert torch.equal(back.fbl.prec, d.fbl.prec) and torch.equal(back.fbl.parts[1].prec, d.fbl.parts[1].prec)
    probe = scenes(4, 5, trigger=True)
    assert np.array_equal(back.purify(probe)[1]["scores"], d.purify(probe)[1]["scores"])
    # a precision that is not exactly symmetric (an older calibration's) is stored whole, and loads back
    d.fbl.prec = d.fbl.prec + 1e-3 * torch.triu(torch.ones_like(d.fbl.prec), 1)
    d.save(str(tmp_path / "whole"))
    assert load_file(str(tmp_path / "whole" / "calibration.safetensors"))["fbl.0.prec"].shape == (m, w, w)
    assert torch.equal(BeraDefender.load(str(tmp_path / "whole"), pol, None).fbl.prec, d.fbl.prec)
    x = torch.randn(3, 4, 4)
    with pytest.raises(ValueError, match="exactly symmetric"):
        pack_precision(x)
    sym = x + x.transpose(1, 2)
    assert torch.equal(unpack_precision(pack_precision(sym), 4), sym)
    with pytest.raises(ValueError, match=r"shape \(P, 10\), got \(3, 9\)"):
        unpack_precision(torch.zeros(3, 9), 4)
