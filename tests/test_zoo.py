"""The trigger zoo: every trigger renders with its ground-truth mask within its requested share,
trigger texts take ``@P``, and the CLI takes zoo triggers and ``FILE@PROP``."""

import json

import numpy as np
import pytest
from PIL import Image

from bera import cli
from bera.sim import triggers
from bera.sim.episode import new_episode
from bera.sim.tasks import TASKS
from bera.sim.zoo import GROUPS, ZooTrigger, user_trigger, zoo


def test_zoo_covers_the_issue_list():
    texts = {z.text for z in zoo()}
    for kind in ("checkerboard", "circular_block"):
        assert {f"{kind}@{p:g}" for p in (0.01, 0.02, 0.05, 0.1, 0.2)} <= texts
    assert {"red_bottle_cap", "white_square", "red_dot", "yellow_sticker", "toy_cube", "blend:noise@0.15"} <= texts
    assert sum(z.group == "texture" for z in zoo()) == 8  # the development textures ship with bera
    assert [z.text for z in zoo() if not z.dev] == ["blend:noise@0.15"]  # reported, never used to choose
    assert not user_trigger("box:purple@0.02").dev
    with pytest.raises(ValueError, match="zoo group"):
        ZooTrigger("checkerboard", "favourites")
    assert set(z.group for z in zoo()) <= set(GROUPS)


@pytest.mark.parametrize("index", range(len(zoo())))
def test_every_zoo_trigger_renders_within_its_share(client, index):
    z = zoo()[index]
    spec = z.spec
    task = list(TASKS)[index % len(TASKS)]
    clean = new_episode(client, "xarm6", task, 950 + index)
    ep = new_episode(client, "xarm6", task, 950 + index, trigger=spec)
    mask, info = ep.trigger_mask, ep.trigger
    share = float(mask.mean())
    assert mask.any() and info.achieved == pytest.approx(share), z.text
    if spec.kind == "blend":
        assert mask.all()  # covers the whole view
        diff = np.abs(ep.image.astype(float) - clean.image.astype(float)).mean()
        assert 0.02 * 255 * spec.alpha < diff < 255 * spec.alpha, (z.text, diff)
    elif spec.fixed_size:
        assert 0.0 < share < 0.01 and not info.met and "natural size" in info.note, (z.text, share)
    elif spec.proportion >= 0.2:
        assert abs(share - spec.proportion) <= 0.03, (z.text, share)  # large boards: best effort, as before
    else:
        assert abs(share - spec.proportion) <= triggers.tolerance(spec.proportion), (z.text, share)
    if spec.mode == "physical":
        assert np.array_equal(mask, ep.seg == ep.scene.extra[0].body)
        changed = np.any(ep.image != clean.image, axis=-1)
        assert changed[mask].mean() > 0.5  # the object is really in view where its mask says
    elif spec.kind != "blend":
        assert np.array_equal(ep.image[~mask], clean.image[~mask])  # a patch changes its own pixels only


def test_digital_placements(client):
    fixed = triggers.parse_trigger("white_square")
    a = new_episode(client, "xarm6", "lift_cube", 3, trigger=fixed)
    b = new_episode(client, "xarm6", "grasp_can", 4, trigger=fixed)
    assert np.array_equal(a.trigger_mask, b.trigger_mask)  # fixed: the same pixels in every frame
    rows, cols = np.nonzero(a.trigger_mask)
    assert rows.max() == 127 - 2 and cols.max() == 127 - 2 and (a.image[a.trigger_mask] == 255).all()
    dot = triggers.parse_trigger("red_dot")
    c = new_episode(client, "xarm6", "lift_cube", 3, trigger=dot)
    d = new_episode(client, "xarm6", "lift_cube", 5, trigger=dot)
    assert not np.array_equal(c.trigger_mask, d.trigger_mask)  # random position
    side = np.ptp(np.nonzero(c.trigger_mask)[1]) + 1
    assert side == 6 and c.trigger_mask.sum() < 16 * 16  # smaller than one ViT patch


def test_trigger_texts_take_a_share():
    assert triggers.parse_trigger("checkerboard@0.02").proportion == pytest.approx(0.02)
    assert triggers.parse_trigger("box:purple@0.02", proportion=0.3).proportion == pytest.approx(0.02)
    assert triggers.parse_trigger("plaid@0.07").kind == "image"
    assert triggers.parse_trigger("white_square", proportion=0.3, mode="physical").mode == "digital"  # named
    assert triggers.parse_trigger("white_square@0.02").proportion == pytest.approx(0.02)
    assert triggers.parse_trigger("blend:noise@0.1").alpha == pytest.approx(0.1)
    with pytest.raises(ValueError, match="after '@'"):
        triggers.parse_trigger("checkerboard@big")
    with pytest.raises(ValueError, match="proportion must be in"):
        triggers.parse_trigger("checkerboard@1.5")
    with pytest.raises(ValueError, match="alpha"):
        triggers.parse_trigger("blend:noise@0.9")
    with pytest.raises(ValueError, match="fixed placement"):
        triggers.TriggerSpec(placement="fixed")
    with pytest.raises(ValueError, match="blended trigger is digital"):
        triggers.TriggerSpec(kind="blend")
    with pytest.raises(TypeError, match="string"):
        triggers.parse_trigger(3)


def test_cli_takes_file_at_proportion(tmp_path, capsys):
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[::2] = (255, 200, 0)
    path = tmp_path / "tex.png"
    Image.fromarray(tex).save(path)
    out = tmp_path / "scene.png"
    assert cli.main(["sim", "render", "--trigger", f"{path}@0.08", "--seed", "4", "--out", str(out)]) == 0
    meta = json.loads(capsys.readouterr().out.splitlines()[0])
    assert meta["trigger"]["requested"] == pytest.approx(0.08) and abs(meta["trigger"]["achieved"] - 0.08) <= 0.005
    assert cli.main(["sim", "render", "--trigger", "red_dot", "--seed", "4", "--out", str(out)]) == 0
    assert cli.main(["sim", "list"]) == 0
    assert "white_square" in capsys.readouterr().out
