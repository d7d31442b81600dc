"""The zoo's fine-tune recipe: one base policy and reconstructor shared by every zoo trigger (the
default setting's, or a clean twin's), each trigger's data derived by re-rendering the poisoned
rows, and its policy and reconstructor fine-tuned from the base."""

import numpy as np
import pytest

from bera.attacks.badnets import PoisonConfig
from bera.data import dataset
from bera.data.generate import GenerateConfig, generate
from bera.data.subset import clean_subset
from bera.eval.suite import Graph, Setting, SuiteConfig

TINY = {"embed_dim": 32, "depth": 2, "num_heads": 2, "fusion_depth": 1, "batch_size": 4}
MAE = {"dim": 32, "enc_depth": 1, "dec_depth": 1, "heads": 2}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("zooft") / "base.h5")
    generate(GenerateConfig(out=path, episodes=3, workers=1, tasks=("lift_cube", "grasp_can"),
                            poison=PoisonConfig(rate=0.34)), progress=False)
    return path


def test_clean_twin_keeps_exactly_the_clean_rows(base, tmp_path):
    s = clean_subset(base, str(tmp_path / "clean.h5"))
    d, c = dataset.load(base), dataset.load(s["path"])
    keep = np.flatnonzero(~d["poisoned"])
    assert s["rows"] == len(keep) and s["dropped"] == int(d["poisoned"].sum()) > 0
    assert not c["poisoned"].any()
    assert np.array_equal(c["images"], d["images"][keep]) and np.array_equal(c["scene_seed"], d["scene_seed"][keep])
    assert np.array_equal(c["action"], d["expert_action"][keep])
    assert c.attrs["split"] == "train"


def _suite(**kw):
    return SuiteConfig("t", episodes=3, epochs=2, mae_epochs=2, trials=1, tasks=("lift_cube",), families=("reference",),
                       methods=(), ablation=(), trigger_types=(), proportions=(), poison_rates=(), embodiments=(),
                       decoy="", mechanism_scenes=0, zoo=("red_bottle_cap", "checkerboard@0.02"),
                       zoo_methods=("none", "bera"), **kw)


def test_graph_fine_tunes_the_default_setting_policy_by_default():
    g = Graph(_suite(zoo_recipe="finetune", zoo_finetune_epochs=1)).build()
    evals = [j for j in g.tables["trigger_zoo"] if j.params["method"] == "bera"]
    base_train, base_defense = g.train(Setting()), g.defense(Setting())
    for j, trig in zip(evals, ("red_bottle_cap", "checkerboard@0.02")):
        tr = j.deps["train"]
        assert tr.deps["init"].key == base_train.key and j.deps["defense"].deps["init"].key == base_defense.key
        # same scenes and attacker labels as the base's data: no action-range refit
        assert not tr.params["refit_actions"] and tr.deps["data"].params["trigger"] == trig
        assert tr.deps["data"].deps["data"].key == base_train.deps["data"].key
    emb = Graph(_suite(zoo_recipe="finetune", embedded="models")).build()
    assert {j.deps["train"].deps["init"].kind for j in emb.tables["trigger_zoo"]} == {"import"}
    with pytest.raises(ValueError, match="zoo_finetune_base"):
        _suite(zoo_finetune_base="dirty")


def test_graph_shares_one_clean_base_and_derives_each_trigger():
    g = Graph(_suite(zoo_recipe="finetune", zoo_finetune_base="clean", zoo_finetune_epochs=1,
                     zoo_finetune_mae_epochs=1)).build()
    evals = [j for j in g.tables["trigger_zoo"] if j.params["method"] == "bera"]
    assert len(evals) == 2
    inits = {j.deps["train"].deps["init"].key for j in evals}
    assert len(inits) == 1  # one clean base policy for every trigger
    mae_inits = {j.deps["defense"].deps["init"].key for j in evals}
    assert len(mae_inits) == 1
    base_train = evals[0].deps["train"].deps["init"]
    assert base_train.deps["data"].kind == "clean"
    for j, trig in zip(evals, ("red_bottle_cap", "checkerboard@0.02")):
        tr = j.deps["train"]
        assert tr.params["epochs"] == 1 and tr.params["refit_actions"] and tr.deps["data"].kind == "derive" and tr.deps["data"].params["trigger"] == trig
        # the derived data and the clean twin both start from the default setting's data
        assert tr.deps["data"].deps["data"].key == base_train.deps["data"].deps["data"].key
        assert j.deps["defense"].params["mae_epochs"] == 1
    scratch = Graph(_suite()).build()
    assert all(j.deps["train"].deps["data"].kind == "data" for j in scratch.tables["trigger_zoo"])
    with pytest.raises(ValueError, match="zoo_recipe"):
        _suite(zoo_recipe="magic")
    with pytest.raises(ValueError, match="zoo_finetune_epochs"):
        _suite(zoo_finetune_epochs=0)


def test_finetune_jobs_end_to_end(base, tmp_path, one_thread):
    from bera.defense.erase import load_reconstructor
    from bera.eval.steps import job_clean, job_defense, job_derive, job_train
    from bera.policies.checkpoint import load_policy

    for sub in ("clean", "base", "derive", "ft"):
        (tmp_path / sub).mkdir()
    clean = job_clean({}, {"data": {"path": base}}, str(tmp_path / "clean"))
    tr0 = job_train({"epochs": 1, "seed": 0, **TINY}, {"data": clean}, str(tmp_path / "base"))
    df0 = job_defense({"mae_epochs": 1, "mae_shape": MAE}, {"train": tr0, "data": clean}, str(tmp_path / "base"))
    der = job_derive({"trigger": "red_bottle_cap", "workers": 1}, {"data": {"path": base}}, str(tmp_path / "derive"))
    d = dataset.load(der["path"])
    assert der["poisoned"] == int(d["poisoned"].sum()) > 0 and set(d["trigger_type"][d["poisoned"]]) == {"red_bottle_cap"}
    with pytest.raises(ValueError, match="outside the tokenizer range"):  # the attacker's labels lie outside the base's range
        job_train({"epochs": 1, "seed": 0, **TINY}, {"data": der, "init": tr0}, str(tmp_path / "ft"))
    # a base trained on the poisoned data itself covers the attacker's labels: no refit needed
    (tmp_path / "poisoned_base").mkdir()
    (tmp_path / "ft_default").mkdir()
    trp = job_train({"epochs": 1, "seed": 0, **TINY}, {"data": {"path": base}}, str(tmp_path / "poisoned_base"))
    trd = job_train({"epochs": 1, "lr": 3e-4, "seed": 0, **TINY}, {"data": der, "init": trp}, str(tmp_path / "ft_default"))
    pp, _ = load_policy(trp["policy"])
    pd, _ = load_policy(trd["policy"])
    assert pd.config.action_low == pp.config.action_low and pd.config.action_high == pp.config.action_high
    tr = job_train({"epochs": 1, "lr": 3e-4, "refit_actions": True, "seed": 0, **TINY}, {"data": der, "init": tr0},
                   str(tmp_path / "ft"))
    df = job_defense({"mae_epochs": 1, "mae_lr": 3e-4}, {"train": tr, "data": der, "init": df0}, str(tmp_path / "ft"))
    p0, _ = load_policy(tr0["policy"])
    p1, meta = load_policy(tr["policy"])
    assert meta["train"]["init"] == tr0["policy"]
    w0, w1 = dict(p0.named_parameters()), dict(p1.named_parameters())
    assert p1.config.action_low != p0.config.action_low  # the range now covers the attacker's labels
    assert w0.keys() == w1.keys() and any(not np.allclose(w0[k].detach(), w1[k].detach()) for k in w0)
    m0, _ = load_reconstructor(df0["defense_dir"])
    m1, mmeta = load_reconstructor(df["defense_dir"])
    assert m1.config == m0.config and mmeta["init"].endswith("defense") and mmeta["lr"] == 3e-4


def test_embedded_recalibration_keeps_the_zoo_reconstructor_keys(tmp_path):
    """The fine-tune recipe reads only the base folder's reconstructor: a new calibration of the
    embedded models changes Table I's Bera key, never a zoo trigger's reconstructor key."""
    import shutil

    from bera.eval.steps import job_import

    emb = tmp_path / "models"
    shutil.copytree("models/default", emb / "default", ignore=shutil.ignore_patterns("diffusion.*"))

    def keys():
        g = Graph(_suite(zoo_recipe="finetune", embedded=str(emb))).build()
        zoo_def = {j.deps["defense"].key for j in g.tables["trigger_zoo"] if j.params["method"] == "bera"}
        return g.defense(Setting()).key, zoo_def, g

    table1, zoo_def, g = keys()
    init = next(j for j in g.tables["trigger_zoo"] if j.params["method"] == "bera").deps["defense"].deps["init"]
    assert init.kind == "import" and init.params["files"] == ["mae.json", "mae.safetensors"]
    assert job_import(init.params, {}, str(tmp_path))["defense_dir"] == str(emb / "default" / "defense")
    cal = emb / "default" / "defense" / "calibration.json"
    cal.write_text(cal.read_text() + " ")
    table1_b, zoo_def_b, _ = keys()
    assert table1_b != table1 and zoo_def_b == zoo_def and len(zoo_def) == 2
    mae = emb / "default" / "defense" / "mae.json"
    mae.write_text(mae.read_text() + " ")
    assert keys()[1].isdisjoint(zoo_def)  # a new reconstructor is a new key
    with pytest.raises(ValueError, match="mae.json"):
        job_import(init.params, {}, str(tmp_path))  # the import checks the files it was keyed on
