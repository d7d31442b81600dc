import subprocess
import sys

import pytest
from PIL import Image

from bera import cli


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "bera.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for name in ("sim", "data", "demo"):
        assert name in out


@pytest.mark.parametrize("argv", [["sim", "--help"], ["sim", "render", "--help"], ["sim", "list", "--help"],
                                  ["data", "--help"], ["data", "generate", "--help"], ["data", "info", "--help"],
                                  ["demo", "--help"]])
def test_every_subcommand_has_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    assert "usage: bera" in capsys.readouterr().out


def test_render_with_mask(tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert cli.main(["sim", "render", "--trigger", "checkerboard", "--mask", "--seed", "4", "--scale", "2", "--out", str(out)]) == 0
    img = Image.open(out)
    assert img.size == (256, 256)
    assert '"achieved"' in capsys.readouterr().out


def test_render_bad_values(tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert cli.main(["sim", "render", "--task", "juggle", "--out", str(out)]) == 2
    assert "unknown task 'juggle'" in capsys.readouterr().err
    assert cli.main(["sim", "render", "--seed", "-3", "--out", str(out)]) == 2
    assert not out.exists()


def test_list_and_info(tmp_path, capsys):
    assert cli.main(["sim", "list"]) == 0
    assert "kuka_iiwa" in capsys.readouterr().out
    path = tmp_path / "d.h5"
    assert cli.main(["data", "generate", "--out", str(path), "--tasks", "lift_cube", "--episodes", "2", "--workers", "1", "--quiet"]) == 0
    assert "scenes/s" in capsys.readouterr().out
    assert cli.main(["data", "info", str(path)]) == 0
    assert "lift_cube" in capsys.readouterr().out


def test_closed_loop_data_generate(tmp_path, capsys):
    from bera.data import dataset

    path = tmp_path / "cl.h5"
    assert cli.main(["data", "generate", "--out", str(path), "--tasks", "lift_cube", "--episodes", "1", "--workers", "1",
                     "--image-size", "64", "--control", "closed-loop", "--steps", "3", "--quiet"]) == 0
    d = dataset.load(str(path), fields=("step", "scene_seed"))
    assert d["step"].tolist() == [0, 1, 2] and len(set(d["scene_seed"].tolist())) == 1
    assert cli.main(["data", "generate", "--out", str(tmp_path / "x.h5"), "--steps", "3"]) == 2
    assert "--control closed-loop" in capsys.readouterr().err


def test_train_and_eval_commands(tmp_path, capsys):
    data = tmp_path / "d.h5"
    assert cli.main(["data", "generate", "--out", str(data), "--tasks", "lift_cube", "--episodes", "4", "--workers", "1", "--quiet"]) == 0
    ck = tmp_path / "policy"
    assert cli.main(["train", "--data", str(data), "--out", str(ck), "--epochs", "1", "--batch-size", "4",
                     "--embed-dim", "32", "--depth", "1", "--heads", "2", "--quiet"]) == 0
    assert (ck / "model.safetensors").exists() and (ck / "config.json").exists()
    out = tmp_path / "eval.json"
    assert cli.main(["eval", "--policy", str(ck), "--trials", "1", "--workers", "1", "--json", str(out), "--quiet"]) == 0
    import json

    rows = json.load(open(out))["rows"]
    assert len(rows) == 1 and rows[0]["task"] == "lift_cube" and rows[0]["n_clean"] == 1
    for key in ("embodiment", "method", "trigger", "proportion", "poison_rate", "CP", "ASR", "TP", "RP", "n_triggered"):
        assert key in rows[0]
    assert rows[0]["poison_rate"] == 0.3 and rows[0]["method"] == "none"
    assert cli.main(["eval", "--policy", str(tmp_path / "missing")]) == 2
    assert cli.main(["eval", "--policy", str(ck), "--defense", "magic"]) == 2


def test_defense_commands(tmp_path, capsys):
    """bera mae train -> calibrate -> defend -> eval --defense bera -> viz, on tiny settings."""
    import json

    import h5py
    import numpy as np

    data = tmp_path / "d.h5"
    assert cli.main(["data", "generate", "--out", str(data), "--tasks", "lift_cube", "--episodes", "10", "--poison-rate", "0.3",
                     "--workers", "1", "--quiet"]) == 0
    ck, dd = tmp_path / "policy", tmp_path / "defense"
    assert cli.main(["train", "--data", str(data), "--out", str(ck), "--epochs", "1", "--batch-size", "4",
                     "--embed-dim", "32", "--depth", "2", "--heads", "2", "--quiet"]) == 0
    assert cli.main(["mae", "train", "--policy", str(ck), "--data", str(data), "--out", str(dd), "--epochs", "1",
                     "--shape", "d32e1d1", "--quiet"]) == 0
    mae_cfg = json.load(open(dd / "mae.json"))["config"]
    assert (mae_cfg["dim"], mae_cfg["enc_depth"], mae_cfg["dec_depth"]) == (32, 1, 1)
    assert cli.main(["mae", "train", "--policy", str(ck), "--data", str(data), "--out", str(tmp_path / "m2"),
                     "--shape", "d32e1"]) == 2
    assert "d32e1" in capsys.readouterr().err
    assert cli.main(["calibrate", "--policy", str(ck), "--reference", str(data), "--out", str(dd), "--share", "1.0"]) == 0
    assert (dd / "mae.safetensors").exists() and (dd / "calibration.safetensors").exists()
    # the counterfactual alarm from the CLI: fitted on the reference + rendered reference decoys, stored with the calibration
    assert cli.main(["calibrate", "--policy", str(ck), "--reference", str(data), "--out", str(dd), "--share", "1.0",
                     "--alarm", "--alarm-per-decoy", "1"]) == 0
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy

    assert build_defense("bera", load_policy(str(ck))[0], str(dd)).alarm is not None
    with pytest.raises(SystemExit, match="reconstructor"):
        cli.main(["calibrate", "--policy", str(ck), "--reference", str(data), "--out", str(tmp_path / "bare"), "--alarm"])
    with h5py.File(data, "r") as f:
        imgs = f["images"][:3]
    src, out = tmp_path / "in.h5", tmp_path / "out.h5"
    with h5py.File(src, "w") as f:
        f["images"] = imgs
    assert cli.main(["defend", "--policy", str(ck), "--defense-dir", str(dd), "--images", str(src), "--out", str(out)]) == 0
    with h5py.File(out, "r") as f:
        assert f["images"].shape == imgs.shape and f["pixel_mask"].shape == imgs.shape[:3]
        keep = ~f["pixel_mask"][()]
        assert np.array_equal(f["images"][()][keep], imgs[keep])
    js = tmp_path / "e.json"
    for name in ("bera", "bera-paper", "bera-no-decoder"):
        assert cli.main(["eval", "--policy", str(ck), "--defense", name, "--defense-dir", str(dd), "--trials", "1",
                         "--workers", "1", "--json", str(js), "--quiet"]) == 0
    row = json.load(open(js))["rows"][0]
    assert row["method"] == "bera-no-decoder" and "localization" in row
    assert cli.main(["eval", "--policy", str(ck), "--defense", "bera", "--trials", "1"]) == 2  # no --defense-dir
    figs = tmp_path / "figs"
    assert cli.main(["viz", "--policy", str(ck), "--defense-dir", str(dd), "--out", str(figs), "--scenes", "2"]) == 0
    assert {p.name for p in figs.iterdir()} == {"attention.png", "tsne.png", "erasure.png"}
