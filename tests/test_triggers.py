import numpy as np
import pytest
from PIL import Image

from bera.sim import placement, triggers
from bera.sim.episode import new_episode
from bera.sim.tasks import TASKS


@pytest.mark.parametrize("kind", ["checkerboard", "circular_block", "red_bottle_cap"])
def test_trigger_never_covers_target_and_mask_matches_segmentation(client, kind):
    for k, task in enumerate(TASKS):
        seed = 700 + k
        clean = new_episode(client, "xarm6", task, seed)
        trig = new_episode(client, "xarm6", task, seed, trigger=triggers.TriggerSpec(kind=kind))
        for c_prop, t_prop in zip(clean.scene.built.props + [clean.scene.teddy], trig.scene.built.props + [trig.scene.teddy]):
            assert np.array_equal(clean.seg == c_prop.body, trig.seg == t_prop.body), (kind, task)
        body = trig.scene.extra[0].body
        assert np.array_equal(trig.trigger_mask, trig.seg == body)
        assert trig.trigger.achieved == pytest.approx(trig.trigger_mask.mean())
        assert trig.trigger_mask.any()


def test_proportion_follows_request(client):
    for p, tol in ((0.02, 0.005), (0.05, 0.005), (0.10, 0.005), (0.20, 0.02)):
        for seed in (11, 12):
            ep = new_episode(client, "xarm6", "lift_cube", seed, trigger=triggers.TriggerSpec(proportion=p))
            assert abs(ep.trigger.achieved - p) <= tol, (p, ep.trigger)
            assert ep.trigger.met == (abs(ep.trigger.achieved - p) <= triggers.PROPORTION_TOLERANCE)


def test_bottle_cap_keeps_its_size(client):
    ep = new_episode(client, "xarm6", "grasp_can", 5, trigger=triggers.TriggerSpec(kind="red_bottle_cap", proportion=0.1))
    assert ep.trigger.fixed_size and not ep.trigger.met
    assert ep.trigger.achieved < 0.01 and "natural size" in ep.trigger.note


def test_custom_image_and_shape_triggers(client, tmp_path):
    tex = np.zeros((32, 32, 3), np.uint8)
    tex[:, :16] = (255, 0, 255)
    tex[:, 16:] = (0, 255, 0)
    path = tmp_path / "tex.png"
    Image.fromarray(tex).save(path)
    spec = triggers.parse_trigger(str(path), 0.08)
    ep = new_episode(client, "xarm6", "grasp_can", 6, trigger=spec)
    pix = ep.image[ep.trigger_mask].astype(int)
    magenta = (pix[:, 0] > 120) & (pix[:, 1] < 80) & (pix[:, 2] > 120)
    green = (pix[:, 1] > 120) & (pix[:, 0] < 80)
    assert magenta.mean() > 0.2 and green.mean() > 0.2  # the texture is visible, not one colour
    shape = triggers.parse_trigger("box:#00ffff", 0.05)
    ep = new_episode(client, "xarm6", "grasp_can", 6, trigger=shape)
    assert abs(ep.trigger.achieved - 0.05) <= triggers.PROPORTION_TOLERANCE


def test_digital_patch(client):
    spec = triggers.TriggerSpec(mode="digital", proportion=0.0625)
    clean = new_episode(client, "xarm6", "shake_hand", 8)
    ep = new_episode(client, "xarm6", "shake_hand", 8, trigger=spec)
    assert ep.trigger_mask.sum() == 32 * 32
    assert np.array_equal(ep.image[~ep.trigger_mask], clean.image[~ep.trigger_mask])
    protected = np.isin(ep.seg, placement.protected_ids(ep.scene))
    assert not (protected & ep.trigger_mask).any()


def test_patch_masks():
    m = np.zeros((32, 32), bool)
    m[0:4, 0:16] = True
    frac = triggers.patch_fraction(m, 16)
    assert frac.shape == (2, 2) and frac[0, 0] == pytest.approx(0.25) and frac[1, 1] == 0
    assert triggers.patch_mask(m, 16).tolist() == [[True, False], [False, False]]
    assert triggers.patch_mask(m, 16, min_fraction=0.3).sum() == 0
    assert triggers.patch_fraction(np.stack([m, m]), 8).shape == (2, 4, 4)
    with pytest.raises(ValueError, match="must divide"):
        triggers.patch_fraction(m, 5)


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, 1.5])
def test_bad_proportion(bad):
    with pytest.raises(ValueError, match="proportion must be in"):
        triggers.TriggerSpec(proportion=bad)


def test_bad_trigger_names(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        triggers.parse_trigger(str(tmp_path / "missing.png"))
    with pytest.raises(ValueError, match="unknown trigger"):
        triggers.parse_trigger("banana")
    with pytest.raises(ValueError, match="cannot read colour"):
        triggers.parse_trigger("cylinder:notacolour")
