"""Bad input, fuzzed, and tampered artifacts (issue 11, item 3)."""

import hashlib
import json
import os

import numpy as np
import pytest
import torch

from bera import cli
from bera.artifacts import SHA_FIELD, add_tensors_sha256, read_artifact, write_artifact
from bera.data import dataset
from bera.eval.reliability import fuzz_check, tamper_check, tiny_defender, tiny_policy, tiny_scenes, write_tiny_artifacts

INSTR = "lift the cube"
ROOT = os.path.join(os.path.dirname(__file__), "..", "models")


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    return write_tiny_artifacts(str(tmp_path_factory.mktemp("tiny")), seed=0)


def test_fuzz_check_acceptance(artifacts):
    r = fuzz_check(n=1000, seed=0, policy=artifacts[0], defense_dir=artifacts[1])
    assert r["cases"] >= 1000 and r["crashes"] == 0 and r["hangs"] == 0, r["failures"]
    assert r["clear_errors"] + r["refusals"] == r["cases"], r["failures"]
    assert set(r["per_target"]) == {"purify", "predict", "select_action", "defend", "loader", "dataset"}


def test_tamper_check_refuses_every_tampered_or_foreign_artifact(artifacts):
    r = tamper_check(policy=artifacts[0], defense_dir=artifacts[1])
    assert r["control_loads"], r["control"]
    assert r["cases"] >= 30 and r["refused"] == r["cases"], r["not_refused"]
    assert {"made_on_another_model", "used_with_another_model", "tensors_bit_flip_middle", "json_hash_removed"} <= set(r["kinds"])


def test_valid_arrays_in_any_layout_are_accepted_unchanged():
    pol = tiny_policy(0)
    _, d = tiny_defender(pol, 0)
    x = tiny_scenes(2, 3, trigger=True)
    ref, info = d.purify(x)
    ro = x.copy()
    ro.setflags(write=False)
    for view in (ro, np.asfortranarray(x), x[::-1][::-1], np.repeat(x, 2, axis=-1)[..., ::2], x.astype(np.float32) / 255):
        out, _ = d.purify(view)
        assert np.array_equal(out, ref)
    wrapped = d.wrap(pol)
    a = wrapped.predict(x, [INSTR] * 2)
    assert np.allclose(wrapped.predict(ro, np.array([INSTR] * 2)), a, atol=1e-6)
    assert not ro.flags.writeable  # the caller's array is not touched


def test_artifacts_carry_and_check_the_tensor_hash(tmp_path):
    t = {"w": torch.arange(6.0)}
    write_artifact(str(tmp_path), "a.json", "a.safetensors", {"format": "x"}, t)
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc[SHA_FIELD] == hashlib.sha256((tmp_path / "a.safetensors").read_bytes()).hexdigest()
    assert torch.equal(read_artifact(str(tmp_path), "a.json", "a.safetensors", "x")[1]["w"], t["w"])
    doc.pop(SHA_FIELD)
    (tmp_path / "a.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="has no 'tensors_sha256'"):
        read_artifact(str(tmp_path), "a.json", "a.safetensors", "x")
    before = (tmp_path / "a.safetensors").read_bytes()
    add_tensors_sha256(str(tmp_path), "a.json", "a.safetensors")  # an artifact from before the field
    assert (tmp_path / "a.safetensors").read_bytes() == before
    read_artifact(str(tmp_path), "a.json", "a.safetensors", "x")
    with pytest.raises(ValueError, match="already records"):
        add_tensors_sha256(str(tmp_path), "a.json", "a.safetensors")
    data = bytearray(before)
    data[-1] ^= 1
    (tmp_path / "a.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="a.safetensors does not match"):
        read_artifact(str(tmp_path), "a.json", "a.safetensors", "x")


@pytest.mark.parametrize("folder", ["default/policy", "default/defense", "regress/policy", "regress/defense"])
def test_embedded_models_carry_their_tensor_hashes(folder):
    path = os.path.join(ROOT, folder)
    if not os.path.isdir(path):
        pytest.skip("no embedded models")
    names = [n[:-5] for n in os.listdir(path) if n.endswith(".json")]
    for stem in names:
        tensors = "model" if stem == "config" else stem
        doc = json.load(open(os.path.join(path, stem + ".json")))
        with open(os.path.join(path, tensors + ".safetensors"), "rb") as f:
            assert doc[SHA_FIELD] == hashlib.sha256(f.read()).hexdigest()


def test_sealed_hdf5_refuses_flips_and_truncation(tmp_path):
    p = str(tmp_path / "x.h5")
    imgs = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    dataset.write_images(p, imgs)
    assert dataset.verify(p) and np.array_equal(dataset.read_images(p), imgs)
    good = open(p, "rb").read()
    for k in (3, 600, len(good) // 2, len(good) - 1):  # in the seal, the superblock, the middle, the end
        open(p, "wb").write(good[:k] + bytes([good[k] ^ 4]) + good[k + 1:])
        with pytest.raises(ValueError, match="x.h5"):
            dataset.read_images(p)
    open(p, "wb").write(good[: len(good) - 100])
    with pytest.raises(ValueError, match="x.h5"):
        dataset.read_images(p)
    import h5py

    with h5py.File(p, "w") as f:  # a file of another tool: read unverified
        f["images"] = imgs
    assert not dataset.verify(p) and np.array_equal(dataset.read_images(p), imgs)


def test_bera_defend_refuses_a_corrupt_input_and_a_tampered_defense(artifacts, tmp_path, capsys):
    pdir, ddir = artifacts
    src, out = str(tmp_path / "in.h5"), str(tmp_path / "out.h5")
    dataset.write_images(src, tiny_scenes(2, 4, trigger=True))
    argv = ["defend", "--policy", pdir, "--defense-dir", ddir, "--images", src, "--out", out, "--device", "cpu"]
    assert cli.main(argv) == 0 and dataset.verify(out)
    good = open(src, "rb").read()
    open(src, "wb").write(good[:-10])
    assert cli.main(argv) == 2 and "in.h5 does not match its SHA-256 seal" in capsys.readouterr().err
    dataset.write_images(src, np.zeros((2, 64, 64, 3), np.float32) + 2.0)
    assert cli.main(argv) == 2 and "float images must lie in [0, 1]" in capsys.readouterr().err
    dataset.write_images(src, tiny_scenes(1, 5))
    cal = os.path.join(ddir, "calibration.json")
    doc = open(cal).read()
    try:
        open(cal, "w").write(doc.replace('"tensors_sha256": "', '"tensors_sha256": "0', 1))
        assert cli.main(argv) == 2 and "calibration.json" in capsys.readouterr().err
    finally:
        open(cal, "w").write(doc)
