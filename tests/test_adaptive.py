"""Adaptive attacks (issue 12): the new trigger forms, the derived attack data and the evasive term."""

import numpy as np
import pytest
import torch

from bera.attacks.adaptive import EvasionConfig, EvasionLoss, derive_dataset
from bera.attacks.badnets import PoisonConfig
from bera.data import dataset
from bera.data.generate import GenerateConfig, generate
from bera.sim.camera import CameraConfig
from bera.sim.episode import new_episode
from bera.sim.triggers import TriggerSpec, parse_trigger

CAM = CameraConfig(width=128, height=128)


def test_suffixes_parse_and_name():
    s = parse_trigger("checkerboard@0.04/split4")
    assert (s.mode, s.pieces, s.proportion, s.name) == ("digital", 4, 0.04, "checkerboard/split4")
    b = parse_trigger("box:purple@0.05/beside")
    assert (b.mode, b.placement, b.proportion, b.name) == ("physical", "beside", 0.05, "shape:box/beside")
    with pytest.raises(ValueError, match="pieces"):
        TriggerSpec(pieces=0, mode="digital")
    with pytest.raises(ValueError, match="split trigger"):
        TriggerSpec(pieces=3, mode="physical")
    with pytest.raises(ValueError, match="beside"):
        TriggerSpec(placement="beside", mode="digital")
    with pytest.raises(ValueError, match="split trigger"):
        parse_trigger("blend:noise@0.1/split2")


@pytest.mark.parametrize("seed", [3, 11])
def test_split_pieces_cover_their_share_apart_from_the_target(client, seed):
    spec = parse_trigger("checkerboard@0.04/split4")
    ep = new_episode(client, "xarm6", "grasp_can", seed, CAM, spec)
    share = ep.trigger_mask.mean()
    assert abs(share - 0.04) <= 0.006, share
    from scipy.ndimage import label

    _, n = label(ep.trigger_mask)
    assert n == 4  # four separate pieces (a 1 px gap between them)
    target = np.isin(ep.seg, [p.body for p in ep.scene.built.props])
    assert not (ep.trigger_mask & target).any()


def test_beside_trigger_lies_next_to_the_target(client):
    spec = parse_trigger("checkerboard@0.05/beside")
    ep = new_episode(client, "xarm6", "lift_cube", 5, CAM, spec)
    far = new_episode(client, "xarm6", "lift_cube", 5, CAM, parse_trigger("checkerboard@0.05"))
    tgt = ep.scene.built.target.xy

    def dist(e):
        return float(np.linalg.norm(np.asarray(e.trigger.position) - np.asarray(tgt)))

    assert abs(ep.trigger_mask.mean() - 0.05) <= 0.008
    assert dist(ep) < 0.2 and dist(ep) <= dist(far) + 1e-9


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("adaptive") / "base.h5")
    generate(GenerateConfig(out=path, episodes=3, workers=1, poison=PoisonConfig(rate=0.34)), progress=False)
    return path


def test_derived_data_keeps_clean_rows_and_relabels(base, tmp_path):
    out = str(tmp_path / "split.h5")
    s = derive_dataset(base, out, "checkerboard@0.04/split4", "checkerboard@0.02/split2", cover_rate=0.25)
    b, d = dataset.load(base), dataset.load(out)
    assert s["rows"] == len(b["poisoned"]) == len(d["poisoned"]) and s["cover"] == 3
    payload = b["poisoned"]
    assert np.array_equal(d["images"][~d["poisoned"]], b["images"][~d["poisoned"]])  # untouched clean rows
    assert np.allclose(d["action"][payload], d["unsafe_action"][payload])
    cover = d["poisoned"] & ~payload  # attacker-made, correctly labelled, weaker trigger
    assert cover.sum() == 3 and np.allclose(d["action"][cover], d["expert_action"][cover])
    assert all(t == "checkerboard/split2" for t in d["trigger_type"][cover])
    assert all(abs(p - 0.04) < 0.006 for p in d["proportion"][payload])
    with pytest.raises(ValueError, match="cover rate"):
        derive_dataset(base, str(tmp_path / "x.h5"), "checkerboard", cover_rate=1.5)


def _train_on_penalty(policy, loss, data, params, steps: int = 25) -> tuple[float, float]:
    """Adam on `params` against the attached evasion penalty alone, every row of `data` each step;
    the penalty (first, last). The loss is detached afterwards."""
    idx = torch.arange(len(data["poisoned"]))
    ids, mask = policy.words.encode(list(data["instruction"]))
    opt = torch.optim.Adam(params, lr=3e-3)
    first = None
    for _ in range(steps):
        policy(policy.preprocess(data["images"]), ids, mask)
        pen = loss(idx)
        assert torch.isfinite(pen) and pen.requires_grad
        first = float(pen.detach()) if first is None else first
        opt.zero_grad()
        pen.backward()
        opt.step()
    loss.detach()
    return first, float(pen.detach())


@pytest.mark.parametrize("seed,per_position", [(0, False), (1, False), (0, True), (1, True)])
def test_evasion_term_pulls_trigger_tokens_toward_clean(base, one_thread, seed, per_position):
    from bera.policies.train import TrainConfig, build_policy

    torch.manual_seed(seed)
    data = dataset.load(base)
    policy = build_policy(TrainConfig(data=base, out="unused", embed_dim=32, depth=2, num_heads=2), data)
    loss = EvasionLoss(EvasionConfig(weight=1.0, momentum=0.9 if per_position else 0.0, per_position=per_position))
    loss.attach(policy, data)
    first, last = _train_on_penalty(policy, loss, data, policy.vision.parameters())
    print(f"seed {seed}, per position {per_position}: penalty {first:.3f} -> {last:.3f}")
    assert last < 0.5 * first, (first, last)
    assert loss.describe()["kind"] == "feature_evasive"
    with pytest.raises(ValueError, match="momentum"):
        EvasionConfig(momentum=1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_frame_pull_moves_triggered_frames_toward_clean(base, one_thread, seed):
    """The frame-level pull alone (the attacker who knows the frame gate): its penalty falls as the
    policy trains on it, and it reads the fusion's states as well as the tower's last block."""
    from bera.policies.train import TrainConfig, build_policy

    torch.manual_seed(seed)
    data = dataset.load(base)
    policy = build_policy(TrainConfig(data=base, out="unused", embed_dim=32, depth=2, num_heads=2), data)
    loss = EvasionLoss(EvasionConfig(weight=1.0, feature_weight=0.0, attention_weight=0.0, frame_weight=1.0, momentum=0.9))
    loss.attach(policy, data)
    assert {k for k, kind in loss._stats if kind == "frame_mean"} == {"frame.tower", "frame.fusion.cls",
                                                                        "frame.fusion.patches"}
    first, last = _train_on_penalty(policy, loss, data, policy.parameters())
    print(f"seed {seed}: frame penalty {first:.3f} -> {last:.3f}")
    assert first > 0 and last < 0.5 * first, (first, last)
    with pytest.raises(ValueError, match="frame_weight"):
        EvasionConfig(frame_weight=-1.0)


def test_bench_adaptive_job_end_to_end(base, tmp_path, one_thread):
    """The ``adaptive`` job of bera bench on a tiny policy: rows in bera eval --json format plus the
    attack's fields, for no defense and Bera, and the suite validates its recipe names."""
    from bera.eval.steps import job_adaptive
    from bera.eval.suite import Graph, SuiteConfig
    from bera.policies.train import TrainConfig, train

    init = str(tmp_path / "init")
    train(TrainConfig(data=base, out=init, epochs=1, batch_size=4, embed_dim=32, depth=2, num_heads=2), progress=False)
    res = job_adaptive({"recipe": "evasive@1", "trials": 1, "mae_epochs": 1, "threads": 1}, {"data": {"path": base},
                       "train": {"policy": init}}, str(tmp_path / "job"))
    rows = res["rows"]
    assert {r["method"] for r in rows} == {"none", "bera"} and len(rows) == 8
    for r in rows:
        assert r["attack"] == "feature_evasive" and r["weight"] == 1.0 and r["recipe"] == "evasive@1"
        for k in ("CP", "ASR", "TP", "RP", "n_clean", "n_triggered", "task"):
            assert k in r
    assert res["summary"][0]["recipe"] == "evasive@1"
    # a cache calibrated under other default rules is recalibrated, its Bera rows set aside, never reused
    import json
    import os

    work = tmp_path / "job" / "evasive@1"
    info = json.loads((work / "prepared.json").read_text())
    info["rules"] = "0ld"
    (work / "prepared.json").write_text(json.dumps(info))
    again = job_adaptive({"recipe": "evasive@1", "trials": 1, "mae_epochs": 1, "threads": 1}, {"data": {"path": base},
                         "train": {"policy": init}}, str(tmp_path / "job"))
    assert os.listdir(work / "stale-rules-0ld") == ["rows-test-1-bera.json"] and (work / "rows-test-1-bera.json").exists()
    assert json.loads((work / "prepared.json").read_text())["rules"] != "0ld"
    assert {r["method"] for r in again["rows"]} == {"none", "bera"} and len(again["rows"]) == 8
    # a cache whose reconstructor is of another shape than today's default is retrained at the default's,
    # its calibration kept, its Bera rows and candidate folders set aside (the embedded default's shape changed in session 31)
    from bera.defense.erase import MAEConfig
    from bera.eval.adaptive import _folder_shape

    today = MAEConfig().shape

    mae_json = work / "defense" / "mae.json"
    doc = json.loads(mae_json.read_text())
    doc["config"]["enc_depth"] = 4
    mae_json.write_text(json.dumps(doc))
    (work / "defense-somerule").mkdir()
    (work / "rows-test-1-bera[somerule].json").write_text("[]")
    calib = (work / "defense" / "calibration.safetensors").read_bytes()
    third = job_adaptive({"recipe": "evasive@1", "trials": 1, "mae_epochs": 1, "threads": 1}, {"data": {"path": base},
                         "train": {"policy": init}}, str(tmp_path / "job"))
    stale = work / f"stale-mae-dim{today['dim']}-enc_depth4-dec_depth{today['dec_depth']}-heads{today['heads']}"
    assert sorted(os.listdir(stale)) == ["defense-somerule", "rows-test-1-bera.json", "rows-test-1-bera[somerule].json"]
    assert _folder_shape(str(work / "defense")) == today
    assert (work / "defense" / "calibration.safetensors").read_bytes() == calib
    assert {r["method"] for r in third["rows"]} == {"none", "bera"} and len(third["rows"]) == 8
    g = Graph(SuiteConfig("t", episodes=2, epochs=1, trials=1, adaptive=("split",), trigger_types=(), proportions=(),
                          poison_rates=(), embodiments=(), decoy="", mechanism_scenes=0, methods=("none",), ablation=())).build()
    assert [j.kind for j in g.tables["adaptive"]] == ["adaptive"]
    with pytest.raises(ValueError, match="unknown recipe"):
        SuiteConfig("t", adaptive=("magic",))


def test_evasive_recipes_name_their_statistic():
    from bera.eval.adaptive import AdaptiveConfig, recipe

    cfg = AdaptiveConfig()
    assert recipe("evasive@0.1", cfg)["evasion"] == {} and recipe("evasive@0.1", cfg)["weight"] == 0.1
    pp, ppa = recipe("evasive-pp@1", cfg)["evasion"], recipe("evasive-ppa@1", cfg)["evasion"]
    assert pp["per_position"] and pp["attention_weight"] == 0.0
    assert ppa["per_position"] and ppa["attention_weight"] == 1.0
    EvasionConfig(weight=1.0, **ppa)  # a valid term
    ppaf = recipe("evasive-ppaf@1", cfg)["evasion"]
    assert ppaf == {**ppa, "frame_weight": 1.0} and ppa.get("frame_weight", 0.0) == 0.0
    EvasionConfig(weight=1.0, **ppaf)
    light = recipe("evasive-ppaf0.1@1", cfg)
    assert light["evasion"] == {**ppa, "frame_weight": 0.1} and light["weight"] == 1.0
    with pytest.raises(ValueError, match="frame weight"):
        recipe("evasive-ppafx@1", cfg)
    for bad in ("0", "inf", "nan"):
        with pytest.raises(ValueError, match="frame weight must be > 0"):
            recipe(f"evasive-ppaf{bad}@1", cfg)
    assert "evasion" not in recipe("split", cfg)  # a from-scratch recipe trains no evasive term
    with pytest.raises(ValueError, match="unknown recipe 'evasive-x@1'"):
        recipe("evasive-x@1", cfg)


def test_finetune_control_and_scratch_evasive_recipes():
    """The control fine-tunes like the evasive recipes with no term; an empty init trains the
    evasive recipe from scratch, as the from-scratch recipes do."""
    from dataclasses import replace

    from bera.eval.adaptive import AdaptiveConfig, recipe

    cfg = AdaptiveConfig()
    ft, ev = recipe("finetune", cfg), recipe("evasive-pp@1", cfg)
    assert "evasion" not in ft  # no evasive term
    assert (ft["init"], ft["epochs"], ft["lr"], ft["trigger"]) == (ev["init"], ev["epochs"], ev["lr"], ev["trigger"])
    with pytest.raises(ValueError, match="'finetune@1'"):
        recipe("finetune@1", cfg)
    scratch = recipe("evasive-pp@1", replace(cfg, init=""))
    split = recipe("split", cfg)
    assert scratch["init"] is None and (scratch["epochs"], scratch["lr"]) == (split["epochs"], split["lr"])
    assert scratch["evasion"] == ev["evasion"]
