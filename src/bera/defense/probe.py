"""The counterfactual probe: erase a suspicious token under FBL's floor, keep it only if it mattered.

Not in the Bera paper: a rule of ours (issue 10), for triggers smaller than a patch (the toy cube,
the yellow sticker: 4-15% of one patch). Their tokens stay under what clean frames reach, so FBL
flags nothing, yet the frame's top token is often in the trigger (docs/results/zoo/session32,
section 4). Flagging that token outright erases too many clean frames; but a trigger is what the
backdoor acts on, so erasing it *moves the action*, while erasing a clean frame's top token
(clutter, a texture edge) mostly does not. So on a frame with nothing flagged whose top token's
combined score passes ``BeraConfig.probe`` times FBL's peak gate, the probe erases that token
(grown as a flagged token is), runs the policy on the rebuild and compares the two actions in
clean-spread units (:func:`bera.defense.alarm.change_score`, ``"global"``):

    moved = ||a_orig - a_rebuilt|| / sqrt(sum_j scale_j^2) > probe_move * control

``scale`` (D,) is the spread of the policy's actions on the clean reference frames and ``control``
the median change between two different reference frames' actions (:func:`bera.defense.alarm.control_level`).
A moved frame acts on its rebuild and counts as erased; any other frame keeps its own action and
counts as not erased (the rebuild was a question, not an answer). An attacker gains nothing from
the probe: it only adds erasures. The wrapped policy (:class:`bera.defense.defended.DefendedPolicy`)
runs it; ``BeraDefender.purify``, which returns images and no actions, does not.

Fitted at calibration (:func:`fit_probe`) on the reference frames and their instructions; stored
with the calibration (``probe.scale`` in ``calibration.safetensors``, ``"probe"`` in its JSON). A
calibration made without instructions (a vision tower calibrated for ``purify`` alone) holds none
and says why (``probe_note``); wrapping a policy behind it is refused, never run without the probe.
"""

from __future__ import annotations

import numpy as np
import torch

from bera.defense.alarm import AlarmConfig, change_score, control_level, joint_scale

#: each joint's scale is at least this share of the median joint's (as the alarm's)
SPREAD_FLOOR = AlarmConfig().spread_floor
#: ``BeraDefender.probe_note``: why a defender holds no probe (None: it holds one)
PROBE_OFF = "off (probe=0)"
PROBE_NO_INSTRUCTIONS = "not fitted: calibrated without the reference frames' instructions"


class Probe:
    """The policy's clean action spread, for the probe's test.

    Args:
        scale: (D,) per-joint spread of the policy's clean reference actions (> 0).
        control: the median change between two clean reference frames' actions, in those units (> 0).
        frames: how many reference frames it was fitted on.
    """

    def __init__(self, scale, control: float, frames: int = 0):
        self.scale = np.asarray(scale, np.float64)
        if self.scale.ndim != 1 or not len(self.scale) or not np.isfinite(self.scale).all() or (self.scale <= 0).any():
            raise ValueError(f"probe scale must be a finite positive (D,) vector, got {self.scale!r}")
        if not (np.isfinite(control) and control > 0):
            raise ValueError(f"probe control level must be a finite number > 0, got {control!r}")
        self.control, self.frames = float(control), int(frames)

    @classmethod
    def fit(cls, actions: np.ndarray) -> "Probe":
        """actions: (N, D) the policy's actions on clean reference frames (N >= 2)."""
        a = np.asarray(actions, np.float64)
        scale = joint_scale(a, SPREAD_FLOOR)
        return cls(scale, control_level(a, scale, AlarmConfig(control=0.5)), len(a))

    def moved(self, a_orig: np.ndarray, a_rebuilt: np.ndarray, factor: float) -> np.ndarray:
        """a_orig, a_rebuilt: (n, D) -> (n,) bool: the rebuild moved the action over `factor`
        control levels (NaN: not moved; the frame keeps its own action)."""
        s = change_score(a_orig, a_rebuilt, self.scale) / self.control
        return np.nan_to_num(s, nan=0.0) > factor

    def state(self) -> tuple[dict, dict]:
        return {"probe.scale": torch.from_numpy(self.scale.astype(np.float32))}, {"control": self.control, "frames": self.frames}

    @classmethod
    def from_state(cls, tensors: dict, doc: dict, where: str) -> "Probe":
        if "probe.scale" not in tensors or not isinstance(doc, dict) or "control" not in doc:
            raise ValueError(f"{where} lists the probe, but lacks probe.scale or its control level")
        try:
            return cls(tensors["probe.scale"].double().numpy(), float(doc["control"]), int(doc.get("frames", 0)))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: the probe's state does not load: {err}") from None


def require(defender) -> None:
    """Refuse a defender whose config asks for the probe but which holds none (calibrated without
    instructions, or a calibration made before the probe)."""
    if defender.config.probe and defender.probe is None:
        raise ValueError(f"probe={defender.config.probe:g} asks for the counterfactual probe, but this calibration holds "
                         f"none ({defender.probe_note or 'a calibration made without it'}): recalibrate with the reference "
                         "frames' instructions (bera calibrate reads them from the data), or use probe=0 "
                         "(bera.defense.rules.gate_config())")


def fit_probe(policy, images: np.ndarray, instructions: list[str], batch_size: int = 64) -> Probe:
    """The probe fitted on the policy's actions on clean reference `images` (N, H, W, 3) uint8."""
    if instructions is None or len(instructions) != len(images):
        raise ValueError("the probe is fitted on the reference frames' actions: give their instructions")
    acts = [np.asarray(policy.predict(images[i:i + batch_size], list(instructions[i:i + batch_size])))
            for i in range(0, len(images), batch_size)]
    return Probe.fit(np.concatenate(acts))


def _upper(loc: dict) -> torch.Tensor:
    """(B, M) scores the probe reads: the clean shortcut's ``probe_upper`` (equal to the exact
    scores wherever those pass the probe's gate, at most the gate elsewhere) when it worked them
    out, else the exact scores (deferred ones worked out)."""
    upper = loc.get("probe_upper")
    if upper is not None:
        return upper.detach()
    scores = loc["scores"]
    return (scores.value() if hasattr(scores, "value") else scores).detach()


def probe_rows(defender, loc: dict) -> np.ndarray:
    """loc: one chunk's localization -> (B,) bool numpy, the frames the probe asks about: nothing
    flagged, every score finite, and the top combined score over ``probe`` times FBL's peak gate
    (the clean shortcut's ``probe_asked`` where it found every bound under that gate)."""
    if loc.get("probe_asked") is not None:  # the clean shortcut's verdict: every bound under the gate
        return loc["probe_asked"]
    flagged = loc["backdoor"].any(dim=1).cpu().numpy()
    if flagged.all():
        return np.zeros(len(flagged), bool)
    tau = defender.fbl.peak_tau
    if not tau:
        raise RuntimeError("the probe reads FBL's peak gate: calibrate with peak_alpha > 0")
    top = _upper(loc).amax(dim=1).cpu().numpy()
    return ~flagged & ~np.asarray(loc["nonfinite"], bool) & np.isfinite(top) & (top > defender.config.probe * tau)


def probe_mask(loc: dict, rows: np.ndarray) -> torch.Tensor:
    """(len(rows), M) bool, 1 = erase: each probed frame's top token (the exact scores' argmax: on
    a probed frame the top passes the gate, where ``probe_upper`` is exact)."""
    upper = _upper(loc)
    top = upper[torch.from_numpy(rows)].argmax(dim=1).cpu()
    mask = torch.zeros(len(rows), upper.shape[1], dtype=torch.bool)
    mask[torch.arange(len(rows)), top] = True
    return mask
