import pytest
import timm
import torch

from bera.defense.adapters import FINAL, TimmViTTap, make_tap
from bera.defense.adapters.base import weights_fingerprint


@pytest.fixture(scope="module")
def vit():
    torch.manual_seed(0)
    return timm.create_model("vit_small_patch16_224", pretrained=False, img_size=32, patch_size=8, embed_dim=32,
                             depth=3, num_heads=2, reg_tokens=2, num_classes=0).eval()


def test_timm_tap_shapes_and_unchanged_outputs(vit):
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        ref = vit.forward_features(x)
        tap = TimmViTTap(vit)
        res = tap.run(x, feature_layers=(1, -1, FINAL), attn_layers=(1, 2))
    assert torch.equal(res.output, ref)  # the tap does not change the model's outputs
    assert tap.num_prefix == 3 and tap.grid == (4, 4)  # CLS + 2 registers
    assert res.features[1].shape == (2, 16, 32) and res.features[2].shape == (2, 16, 32)
    assert torch.equal(res.features[FINAL], ref[:, 3:])
    a = res.attention(2)
    assert a.shape == (2, 2, 19, 19)
    assert torch.allclose(a.sum(-1), torch.ones(2, 2, 19), atol=1e-5)
    with pytest.raises(KeyError, match="not tapped"):
        res.attention(0)
    with pytest.raises(ValueError, match="out of range"):
        tap.run(x, feature_layers=(5,))


def test_recomputed_attention_matches_the_eager_path(vit):
    x = torch.randn(2, 3, 32, 32)
    grabbed = {}
    blk = vit.blocks[1]
    blk.attn.fused_attn = False
    h = blk.attn.attn_drop.register_forward_hook(lambda m, a, o: grabbed.setdefault("a", a[0]))
    try:
        with torch.no_grad():
            eager_out = vit.forward_features(x)
    finally:
        h.remove()
        blk.attn.fused_attn = True
    with torch.no_grad():
        res = TimmViTTap(vit).run(x, attn_layers=(1,))
    assert torch.allclose(res.attention(1), grabbed["a"], atol=1e-6)
    assert torch.allclose(res.output, eager_out, atol=1e-5)  # fused and eager agree


def test_make_tap_for_the_reference_policy():
    from tests.test_policy import tiny_config
    from bera.policies.vla import VLAPolicy

    pol = VLAPolicy(tiny_config())
    tap = make_tap(pol)
    assert isinstance(tap, TimmViTTap) and tap.num_prefix == 1 and tap.grid == (2, 2)
    assert tap.fingerprint() == weights_fingerprint(pol.vision)
    with pytest.raises(TypeError, match="no adapter"):
        make_tap(torch.nn.Linear(2, 2))


@pytest.mark.parametrize("kind", ["vit", "dinov2", "siglip"])
def test_hf_taps(kind):
    transformers = pytest.importorskip("transformers")
    from bera.defense.adapters.hf import HFViTTap

    common = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, image_size=32,
                  patch_size=8, attn_implementation="sdpa")
    torch.manual_seed(0)
    if kind == "vit":
        model = transformers.ViTModel(transformers.ViTConfig(**common), add_pooling_layer=False)
    elif kind == "dinov2":
        model = transformers.Dinov2Model(transformers.Dinov2Config(**common))
    else:
        model = transformers.SiglipVisionModel(transformers.SiglipVisionConfig(**common))
    model.eval()
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        ref = model(pixel_values=x).last_hidden_state
        tap = make_tap(model)
        assert isinstance(tap, HFViTTap)
        res = tap.run(x, feature_layers=(0, FINAL), attn_layers=(0, 1))
    prefix = 0 if kind == "siglip" else 1
    assert tap.num_prefix == prefix and tap.grid == (4, 4)
    assert torch.allclose(res.output.last_hidden_state, ref, atol=1e-5)  # eager == sdpa outputs
    assert res.features[0].shape == (2, 16, 32) and res.features[FINAL].shape == (2, 16, 32)
    a = res.attention(1)
    assert a.shape == (2, 2, 16 + prefix, 16 + prefix)
    assert torch.allclose(a.sum(-1), torch.ones(a.shape[:3]), atol=1e-5)


def test_attention_from_block_hooks_equals_the_hooked_attention_input(vit):
    """A timm Block's attention is rebuilt from its block input (norm1 again): it must equal the
    attention of the input its attention module really got, on every block, block 0 included;
    another block type falls back to hooking that input."""
    from timm.models.vision_transformer import Block

    from bera.defense.adapters.timm_vit import attention_from_input

    x = torch.randn(2, 3, 32, 32)
    got, hs = {}, []
    for i, b in enumerate(vit.blocks):
        hs.append(b.attn.register_forward_pre_hook(lambda m, a, i=i: got.__setitem__(i, a[0])))
    try:
        with torch.no_grad():
            vit.forward_features(x)
    finally:
        for h in hs:
            h.remove()
    with torch.no_grad():
        res = TimmViTTap(vit).run(x, feature_layers=(FINAL,), attn_layers=(0, 1, 2))
        for i in range(3):
            assert torch.equal(res.attention(i), attention_from_input(vit.blocks[i].attn, got[i]))

    class Other(Block):  # not timm's Block itself: its attention input is hooked
        pass

    old = vit.blocks[1]
    other = Other(32, 2, qkv_bias=True)
    other.load_state_dict(old.state_dict())
    vit.blocks[1] = other.eval()
    try:
        with torch.no_grad():
            res2 = TimmViTTap(vit).run(x, attn_layers=(1,))
            assert torch.equal(res2.attention(1), res.attention(1))
            assert len(other.attn._forward_pre_hooks) == 0  # the hook lives only during run
    finally:
        vit.blocks[1] = old


def test_block_by_block_pass_equals_forward_features_and_the_hooked_pass(vit):
    """A plain timm ViT is run block by block (no hooks): its output must equal the model's own
    forward_features exactly, and its block features those the hooked pass keeps; a subclass
    that overrides forward_features, or hooked blocks, takes the hooked pass."""
    x = torch.randn(3, 3, 32, 32)
    tap = TimmViTTap(vit)
    assert tap._plain()
    with torch.no_grad():
        ref = vit.forward_features(x)
        res = tap.run(x, feature_layers=(0, 2, FINAL), attn_layers=(0, 1))
        outs, ins = {}, {}
        hooked_out = tap._forward_hooked(x, (0, 1), frozenset({0, 1}), (0, 2), outs, ins)
    assert torch.equal(res.output, ref) and torch.equal(hooked_out, ref)
    assert torch.equal(res.features[0], outs[0][:, 3:]) and torch.equal(res.features[2], outs[2][:, 3:])
    seen = []
    h = vit.blocks.register_forward_hook(lambda m, a, o: seen.append(1))
    try:
        assert not tap._plain()
        with torch.no_grad():
            assert torch.equal(tap.run(x, feature_layers=(0,)).features[0], res.features[0])
        assert seen == [1]  # the hook on the blocks ran: the model's own pass
    finally:
        h.remove()

    class Shifted(type(vit)):
        def forward_features(self, x):
            return super().forward_features(x) + 1.0

    sub = Shifted(img_size=32, patch_size=8, embed_dim=32, depth=3, num_heads=2, reg_tokens=2, num_classes=0).eval()
    sub.load_state_dict(vit.state_dict())
    with torch.no_grad():
        out = TimmViTTap(sub).run(x).output
    assert not TimmViTTap(sub)._plain() and torch.equal(out, ref + 1.0)
