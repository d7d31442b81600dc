import json
import os

import numpy as np
import pytest
import torch

from bera.policies.checkpoint import load_policy, save_policy
from bera.policies.tokenizers import ActionTokenizer, WordTokenizer
from bera.policies.vla import PolicyConfig, VLAPolicy


def tiny_config(**kw):
    base = dict(joint_names=("a", "b", "c"), tasks=("lift_cube",), image_size=32, patch_size=16, embed_dim=32,
                depth=2, num_heads=2, fusion_depth=1, vocab=("lift", "the", "cube"), bins=16,
                action_low=(-1.0, -1.0, 0.0), action_high=(1.0, 1.0, 2.0))
    base.update(kw)
    return PolicyConfig(**base)


def test_action_tokenizer_round_trip():
    tok = ActionTokenizer([-1.0, 0.0], [1.0, 2.0], bins=256)
    a = np.random.default_rng(0).uniform([-1, 0], [1, 2], size=(500, 2))
    back = tok.decode(tok.encode(a))
    assert np.all(np.abs(back - a) <= tok.width / 2 + 1e-12)
    edge = np.array([[-1.0, 2.0]])
    assert tok.encode(edge).tolist() == [[0, 255]]
    with pytest.raises(ValueError, match="outside the tokenizer range"):
        tok.encode(np.array([[1.5, 1.0]]))
    probs = torch.zeros(1, 2, 256)
    probs[0, 0, 10] = 1.0
    probs[0, 1, 200] = 1.0
    assert np.allclose(tok.decode_probs(probs), tok.decode(np.array([[10, 200]])))
    fit = ActionTokenizer.fit(a)
    assert np.all(fit.low < a.min(0)) and np.all(fit.high > a.max(0))


def test_word_tokenizer():
    tok = WordTokenizer.from_texts(["lift the cube", "grasp the can"], max_len=4)
    ids, mask = tok.encode(["Lift the CUBE!", "shake the hand"])
    assert mask.sum(1).tolist() == [3, 3]
    assert ids[1, 0].item() == 1 and ids[1, 2].item() == 1  # unknown words -> [UNK]
    with pytest.raises(ValueError, match="at most 4"):
        tok.encode(["one two three four five"])
    with pytest.raises(ValueError, match="no words"):
        tok.encode(["!!"])


def test_one_training_step_lowers_the_loss():
    torch.manual_seed(0)
    pol = VLAPolicy(tiny_config())
    images = torch.randint(0, 256, (8, 32, 32, 3), dtype=torch.uint8)
    ids, mask = pol.words.encode(["lift the cube"] * 8)
    targets = torch.randint(0, 16, (8, 3))
    opt = torch.optim.SGD(pol.parameters(), lr=0.05)
    before = pol.loss(pol(pol.preprocess(images), ids, mask), targets)
    opt.zero_grad()
    before.backward()
    opt.step()
    after = pol.loss(pol(pol.preprocess(images), ids, mask), targets)
    assert after.item() < before.item()


def test_plain_cross_entropy_option():
    pol = VLAPolicy(tiny_config(label_sigma=0.0))
    logits = torch.zeros(2, 3, 16)
    assert pol.loss(logits, torch.zeros(2, 3, dtype=torch.long)).item() == pytest.approx(np.log(16))


def test_checkpoint_round_trip_identical_actions(tmp_path):
    torch.manual_seed(1)
    pol = VLAPolicy(tiny_config())
    images = np.random.default_rng(0).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    instr = ["lift the cube"] * 4
    a = pol.predict(images, instr)
    sha = save_policy(pol, str(tmp_path / "ck"), {"seed": 1})
    pol2, meta = load_policy(str(tmp_path / "ck"))
    assert meta["sha256"] == sha and meta["seed"] == 1
    assert np.array_equal(pol2.predict(images, instr), a)
    assert pol2.select_action({"image": images[0], "instruction": instr[0]}).shape == (3,)


def test_pickled_and_corrupt_checkpoints_are_refused(tmp_path):
    pol = VLAPolicy(tiny_config())
    folder = tmp_path / "ck"
    save_policy(pol, str(folder))
    weights = folder / "model.safetensors"
    good = weights.read_bytes()
    torch.save(pol.state_dict(), weights)  # a pickle in disguise
    with pytest.raises(ValueError, match="pickled"):
        load_policy(str(folder))
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="corrupt"):
        load_policy(str(folder))
    weights.write_bytes(good)
    doc = json.loads((folder / "config.json").read_text())
    doc["policy"]["embed_dim"] = 64
    (folder / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="does not match|shape"):
        load_policy(str(folder))
    (folder / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy(str(folder))
    with pytest.raises(FileNotFoundError):
        load_policy(str(tmp_path / "nowhere"))


def test_predict_validates_inputs():
    pol = VLAPolicy(tiny_config())
    with pytest.raises(ValueError, match="uint8"):
        pol.predict(np.zeros((1, 32, 32, 3), np.float32), ["lift the cube"])
    with pytest.raises(ValueError, match=r"\(N, 32, 32, 3\)"):
        pol.predict(np.zeros((1, 64, 64, 3), np.uint8), ["lift the cube"])
    with pytest.raises(ValueError, match="instructions"):
        pol.predict(np.zeros((2, 32, 32, 3), np.uint8), ["lift the cube"])
    with pytest.raises(ValueError, match="empty batch"):
        pol.predict(np.zeros((0, 32, 32, 3), np.uint8), [])


def test_config_validation():
    with pytest.raises(ValueError, match="must divide"):
        tiny_config(image_size=30)
    with pytest.raises(ValueError, match="one per joint"):
        tiny_config(action_low=(0.0,))
    with pytest.raises(ValueError, match="unknown policy config fields"):
        PolicyConfig.from_dict({**tiny_config().to_dict(), "colour": 1})


def test_fusion_attention_is_the_attention_the_fusion_runs():
    """Each layer's attention, recomputed layer by layer, is the attention of the fusion's own
    forward: the last layer's output rebuilt from it matches ``action_logits``'s fusion pass."""
    torch.manual_seed(0)
    pol = VLAPolicy(tiny_config(fusion_depth=2)).eval()
    img = torch.randint(0, 255, (3, 32, 32, 3), dtype=torch.uint8).numpy()
    ids, mask = pol.words.encode(["lift the cube", "lift", "the cube"])
    with torch.no_grad():
        vis = pol.encode_images(pol.preprocess(img))
        attn = pol.fusion_attention(vis, ids, mask)
        x, pad = pol._fusion_input(vis, ids, mask)
        s = x.shape[1]
        assert attn.shape == (2, 3, s, s)
        assert torch.allclose(attn.sum(-1), torch.ones(2, 3, s), atol=1e-5)
        # keys of padded text slots get no attention
        t0 = vis.shape[1]
        padded = ~mask.bool()
        for i in range(3):
            cols = t0 + torch.nonzero(padded[i]).flatten()
            if len(cols):
                assert float(attn[:, i][..., cols].abs().max()) == 0.0
        # the first layer's text rows give text_relevance
        rel = pol.text_relevance(vis, ids, mask)
        p = pol.num_prefix_tokens
        m = mask.float().unsqueeze(-1)
        want = (attn[0][:, t0:t0 + ids.shape[1], p:t0] * m).sum(1) / m.sum(1)
        assert torch.allclose(rel, want, atol=1e-6)
        # the manual layer loop is the fusion's forward
        y = x
        for layer in pol.fusion.layers:
            y = layer(y, src_key_padding_mask=pad)
        assert torch.allclose(y, pol.fusion(x, src_key_padding_mask=pad), atol=1e-5)


def test_word_tokenizer_memo_gives_fresh_results_and_stays_bounded():
    """The tokenizer keeps the ids of instructions it has seen: the same tensors as a fresh
    tokenizer, errors as before, and never more than KNOWN instructions kept."""
    from bera.policies import tokenizers as tk

    a, b = tk.WordTokenizer(["lift", "the", "cube", "red"], 4), tk.WordTokenizer(["lift", "the", "cube", "red"], 4)
    texts = ["lift the cube", "lift the red cube", "lift the cube"]
    for _ in range(2):
        ids, mask = a.encode(texts)
        assert torch.equal(ids, b.encode(texts)[0]) and torch.equal(mask, b.encode(texts)[1])
    ids[0, 0] = 99  # a caller changing its tensors does not change what the next call gets
    assert a.encode(["lift the cube"])[0][0, 0].item() == a.index["lift"]
    with pytest.raises(ValueError, match="at most 4"):
        a.encode(["lift the red cube now"])
    with pytest.raises(ValueError, match="no words"):
        a.encode(["  "])
    for i in range(tk.KNOWN + 10):
        a.token_lists([f"cube {i}"])
    assert len(a._known) <= tk.KNOWN


def test_a_safetensors_header_whose_length_starts_with_0x80_is_not_taken_for_a_pickle(tmp_path):
    """The pickle sniff reads the safetensors signature first: a header of 0x180 bytes starts the
    file with 0x80 (its little-endian length), as a pickle does, and must load."""
    import pickle

    import torch
    from safetensors.torch import load_file

    from bera.artifacts import refuse_pickles

    refuse_pickles("x", (0x180).to_bytes(8, "little") + b'{"a":{')  # a safetensors header: no error
    with pytest.raises(ValueError, match="pickled"):
        refuse_pickles("x", pickle.dumps({"a": 1}, protocol=4))
    with pytest.raises(ValueError, match="not a safetensors"):
        refuse_pickles("x", b"hello world, not tensors")
    from bera.artifacts import write_artifact, read_artifact

    for n in range(1, 300):  # some tensor name lengths put the header's first byte at 0x80 (128 bytes)
        t = {"w" * n: torch.zeros(2)}
        write_artifact(str(tmp_path / str(n)), "a.json", "a.safetensors", {"format": "t"}, t)
        head = open(tmp_path / str(n) / "a.safetensors", "rb").read(1)
        doc, back = read_artifact(str(tmp_path / str(n)), "a.json", "a.safetensors", "t")
        assert torch.equal(back["w" * n], t["w" * n])
        if head == b"\x80":
            break
    else:
        pytest.fail("no header length with 0x80 as its first byte was tried")
