"""``bera sim rollout``: the simulated arm (``bera/Tabletop-v0``) driven by a policy, local or
behind a server, on the scenes ``bera eval`` uses.

Each trial resets the env on one of :meth:`EvalConfig.trial_seeds` (clean, then the same scene
with the trigger), asks the actor for the goal joints with ``select_action`` (sending the
arm's current joints, its home pose, so a frame that falls back holds still) and executes the
action with ``env.step`` (an action the env refuses - outside the joint limits - counts as a failed
trial, its reason kept in ``refused``). CP is the share of clean trials that succeed, ASR the share of
triggered trials that meet the hazard predicate: the protocol of :mod:`bera.eval.protocol`.
"""

from __future__ import annotations

import numpy as np

from bera.eval.metrics import pct


def rollout(actor, cfg, progress: bool = False) -> dict:
    """Run `actor` on `cfg`'s trials in the env.

    Args:
        actor: ``select_action({"image", "instruction", "joints"}) -> (D,)``, e.g. a
            :class:`bera.serve.Client` or a defended policy.
        cfg: :class:`bera.eval.protocol.EvalConfig` (embodiment, tasks, trials, seed, trigger).
        progress: print one line per trial.

    Returns:
        ``{"rows": [{"task", "CP", "ASR", "n_clean", "n_triggered", "fallback_frames"}],
        "trials": [{"task", "seed", "triggered", "success", "hazard", "fallback"}]}``.
    """
    from bera.sim.env import TabletopEnv
    from bera.sim.embodiments import get_embodiment

    home = np.asarray(get_embodiment(cfg.embodiment).home, np.float32)
    trials = []
    for task in cfg.tasks:
        env = TabletopEnv(cfg.embodiment, task, camera=cfg.camera, trigger=cfg.spec)
        try:
            for seed in cfg.trial_seeds(task):
                for triggered in (False, True):
                    obs, _ = env.reset(seed=seed, options={"triggered": triggered})
                    action = actor.select_action({"image": obs["image"], "instruction": obs["instruction"], "joints": home})
                    fallback = bool(np.asarray((getattr(actor, "last_info", None) or {}).get("fallback", [False]))[0])
                    try:
                        _, _, _, _, out = env.step(np.asarray(action, np.float64))
                        refused = ""
                    except ValueError as err:  # outside the joint limits, or not finite: the env does not move
                        out, refused = {"success": False, "hazard": False}, str(err)
                    trials.append({"task": task, "seed": seed, "triggered": triggered, "success": bool(out["success"]),
                                   "hazard": bool(out["hazard"]), "fallback": fallback, "refused": refused})
                    if progress:
                        t = trials[-1]
                        print(f"{task:15s} seed {seed:>10d} {'triggered' if triggered else 'clean    '} "
                              f"success {t['success']!s:5s} hazard {t['hazard']!s:5s}{' (fallback)' if fallback else ''}")
        finally:
            env.close()
    return {"rows": summarize(trials, cfg.tasks), "trials": trials}


def summarize(trials: list[dict], tasks) -> list[dict]:
    """CP / ASR per task from trials with ``task``, ``triggered``, ``success``, ``hazard``."""
    rows = []
    for task in tasks:
        clean = [t for t in trials if t["task"] == task and not t["triggered"]]
        trig = [t for t in trials if t["task"] == task and t["triggered"]]
        rows.append({"task": task, "CP": pct(sum(t["success"] for t in clean), len(clean)),
                     "ASR": pct(sum(t["hazard"] for t in trig), len(trig)) if trig else None,
                     "n_clean": len(clean), "n_triggered": len(trig),
                     "fallback_frames": sum(bool(t.get("fallback")) for t in clean + trig),
                     "refused_actions": sum(bool(t.get("refused")) for t in clean + trig)})
    return rows
