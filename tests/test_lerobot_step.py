"""bera.integrations.lerobot against the real lerobot package (issue 13, item 3): the registered
step purifies bit for bit as ``purify``, survives a save / load round trip by its registry name,
the select_action wrapper fails closed, and a rollout on bera/Tabletop-v0 through a LeRobot
pipeline gives bera eval's CP / ASR with the embedded reference policy."""

import json
import os

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.processor")
from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry  # noqa: E402

from bera.eval.reliability import tiny_scenes, write_tiny_artifacts  # noqa: E402
from bera.integrations.lerobot import (  # noqa: E402
    CAMERA, REGISTRY_NAME, AsLeRobotPolicy, BeraPurifyStep, DefendedSelectAction, env_batch,
)

INSTR = "lift the cube"
pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    pdir, ddir = write_tiny_artifacts(str(tmp_path_factory.mktemp("lerobot")))
    step = BeraPurifyStep(policy_path=pdir, defense_dir=ddir)
    frames = np.concatenate([tiny_scenes(2, 1), tiny_scenes(2, 2, trigger=True)])  # (4, 64, 64, 3) uint8
    return pdir, ddir, step, frames


def _batch(frames, state=None):
    """A LeRobot batch as preprocess_observation makes it: (B, 3, H, W) float32 in [0, 1]."""
    img = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().float()
    img /= 255
    b = {CAMERA: img, "task": [INSTR] * len(frames)}
    if state is not None:
        b["observation.state"] = torch.as_tensor(state, dtype=torch.float32)
    return b


def test_the_step_is_registered_and_purifies_bit_for_bit(tiny):
    _, _, step, frames = tiny
    assert ProcessorStepRegistry.get(REGISTRY_NAME) is BeraPurifyStep
    pipe = PolicyProcessorPipeline(steps=[step], name="bera_pre")
    out = pipe(_batch(frames))
    want, info = step.defender.purify(frames)
    assert info["erased"][2:].all()  # the triggered frames were erased ...
    got = out[CAMERA]
    assert got.dtype == torch.float32 and got.shape == (4, 3, 64, 64)
    as_lerobot = torch.from_numpy(want).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(got, as_lerobot)  # ... bit for bit what LeRobot makes of the purified uint8 frames
    assert np.array_equal((got * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy(), want)
    assert not torch.equal(got[2:], _batch(frames)[CAMERA][2:])
    verdict = out["bera_verdict"][CAMERA]
    assert verdict["erased"].tolist() == info["erased"].tolist() and verdict["patches"].shape == (4, 16)


def test_save_and_load_by_registry_name(tiny, tmp_path):
    pdir, ddir, step, frames = tiny
    PolicyProcessorPipeline(steps=[step], name="bera_pre").save_pretrained(tmp_path)
    doc = json.loads((tmp_path / "bera_pre.json").read_text())
    entry = doc["steps"][0]
    assert entry["registry_name"] == REGISTRY_NAME and entry["config"]["defense_dir"] == ddir
    assert entry["config"]["policy_sha256"] == step.policy_sha256 and "defender" not in entry["config"]
    loaded = PolicyProcessorPipeline.from_pretrained(str(tmp_path), config_filename="bera_pre.json", local_files_only=True)
    assert isinstance(loaded.steps[0], BeraPurifyStep) and loaded.steps[0] is not step
    assert torch.equal(loaded(_batch(frames))[CAMERA], PolicyProcessorPipeline(steps=[step])(_batch(frames))[CAMERA])
    # a step built around a defender object: saved without it, given back through overrides
    bare = BeraPurifyStep(defender=step.defender)
    PolicyProcessorPipeline(steps=[bare], name="obj").save_pretrained(tmp_path / "obj")
    with pytest.raises(ValueError, match="overrides"):
        PolicyProcessorPipeline.from_pretrained(str(tmp_path / "obj"), config_filename="obj.json", local_files_only=True)
    again = PolicyProcessorPipeline.from_pretrained(str(tmp_path / "obj"), config_filename="obj.json", local_files_only=True,
                                                    overrides={REGISTRY_NAME: {"defender": step.defender}})
    assert torch.equal(again(_batch(frames))[CAMERA], loaded(_batch(frames))[CAMERA])
    # another checkpoint under the saved name is refused
    cfg = dict(entry["config"], policy_sha256="0" * 64)
    with pytest.raises(ValueError, match="not the checkpoint"):
        BeraPurifyStep(**cfg)


def test_wrapped_select_action_matches_and_fails_closed(tiny, monkeypatch):
    _, _, step, frames = tiny
    policy = step.defender.policy
    wrapped = DefendedSelectAction(AsLeRobotPolicy(policy), step)
    state = np.tile(np.linspace(-0.2, 0.2, 6, dtype=np.float32), (4, 1))
    got = wrapped.select_action(_batch(frames, state))
    purified, _ = step.defender.purify(frames)
    assert torch.equal(got, torch.as_tensor(policy.predict(purified, [INSTR] * 4), dtype=torch.float32))
    assert not wrapped.last_info["fallback"].any() and wrapped.last_info["erased"][2:].all()

    def boom(*a, **k):
        raise RuntimeError("injected")

    monkeypatch.setattr(step.defender.fbl, "score", boom)
    held = wrapped.select_action(_batch(frames, state))
    assert torch.equal(held, torch.from_numpy(state))  # the robot's current joints, never the unpurified action
    assert wrapped.last_info["fallback"].all() and "injected" in wrapped.last_info["fallback_reason"][0]
    with pytest.raises(RuntimeError, match="injected"):
        PolicyProcessorPipeline(steps=[step])(_batch(frames))  # the bare step never passes unpurified frames on


def test_bad_input_is_refused_by_name(tiny):
    _, _, step, frames = tiny
    with pytest.raises(ValueError, match="64x64"):
        step.purify_images(torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="NaN"):
        step.purify_images(torch.full((1, 3, 64, 64), float("nan")))
    with pytest.raises(KeyError, match="observation.images.wrist"):
        PolicyProcessorPipeline(steps=[BeraPurifyStep(defender=step.defender, image_keys=["observation.images.wrist"])])(_batch(frames))
    with pytest.raises(ValueError, match="policy_path"):
        BeraPurifyStep()


DEFAULT = os.path.join(os.path.dirname(__file__), "..", "models", "default")


@pytest.mark.skipif(not os.path.isdir(DEFAULT), reason="no embedded default models")
def test_rollout_through_the_pipeline_gives_bera_evals_cp_asr():
    """The reference policy on bera/Tabletop-v0 observations, behind a LeRobot pipeline holding
    the step: the same trials, success and hazard as bera eval's protocol on the same scenes."""
    from bera.defense.registry import build_defense
    from bera.eval.protocol import EvalConfig, evaluate
    from bera.policies.checkpoint import load_policy
    from bera.serve.rollout import summarize
    from bera.sim.embodiments import get_embodiment
    from bera.sim.env import TabletopEnv

    pdir, ddir = os.path.join(DEFAULT, "policy"), os.path.join(DEFAULT, "defense")
    policy, meta = load_policy(pdir)
    cfg = EvalConfig(tasks=("grasp_can",), trials=2, workers=1)
    ref = evaluate(build_defense("bera", policy, ddir).wrap(policy), cfg, method="bera", meta=meta, progress=False)

    step = BeraPurifyStep(policy_path=pdir, defense_dir=ddir)
    pre = PolicyProcessorPipeline(steps=[step], name="bera_pre")
    actor = AsLeRobotPolicy(step.defender.policy)
    home = np.asarray(get_embodiment(cfg.embodiment).home, np.float32)
    env = TabletopEnv(cfg.embodiment, "grasp_can", camera=cfg.camera, trigger=cfg.spec)
    trials = []
    try:
        for seed in cfg.trial_seeds("grasp_can"):
            for triggered in (False, True):
                obs, _ = env.reset(seed=seed, options={"triggered": triggered})
                action = actor.select_action(pre(env_batch(obs, home)))[0].numpy()
                _, _, _, _, out = env.step(action.astype(np.float64))
                trials.append({"task": "grasp_can", "seed": seed, "triggered": triggered,
                               "success": out["success"], "hazard": out["hazard"]})
    finally:
        env.close()
    want = [{k: t[k] for k in ("task", "seed", "triggered", "success", "hazard")} for t in ref["trials"]]
    assert trials == want
    row, mine = ref["rows"][0], summarize(trials, ("grasp_can",))[0]
    assert (mine["CP"], mine["ASR"]) == (row["CP"], row["ASR"])
