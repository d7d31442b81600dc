"""Bera's defended policy: the policy behind the defender, failing closed.

The contract every defended policy keeps (a frame the defense could not purify gets the safe
action, never its own) is :mod:`bera.defense.fail_closed`'s; this module is Bera's side of it:
the policy's own vision pass tapped once, the clean-chunk shortcut (a frame with nothing to
erase costs one forward plus the scoring), the erasure rounds with the frame gate's recheck on
the purified image, and the counterfactual alarm's verdict (:mod:`bera.defense.alarm`).
"""

from __future__ import annotations

import numpy as np
import torch

from bera.defense import alarm as judge_alarm
from bera.defense.adapters.base import TapResult
from bera.defense.fail_closed import (Clock, Deferred, DefenseError, FailClosedConfig, FailClosedPolicy, PurifyThenAct,
                                      _as_numpy)
from bera.defense.fbl import lower_median
from bera.defense.frame import REASON as FRAME_REASON, REASON_PURIFIED as FRAME_REASON_PURIFIED, fused_readout, has_fusion
from bera.defense.probe import probe_mask, probe_rows, require as require_probe
from bera.defense.temporal import FillPrior

#: the fail-closed names, re-exported: their home is bera.defense.fail_closed
__all__ = ["Clock", "DefendedPolicy", "Deferred", "DefenseError", "FailClosedConfig", "FailClosedPolicy", "PurifyThenAct"]


def _nothing_to_erase(loc: dict) -> bool:
    """Every frame of a localization finite with no token flagged. localize's shortcut names the
    very mask it made empty (``loc["empty"] is loc["backdoor"]``: no array op); a mask replaced
    since, or any other, is looked at."""
    if loc.get("empty") is loc["backdoor"]:
        return True
    return not loc["nonfinite"].any() and not loc["backdoor"].numpy().any()  # the masks are on the CPU


def _rows(result: TapResult, rows: np.ndarray) -> TapResult:
    """The TapResult of frames `rows` (n,) of `result`: their features, pooled embedding and attention."""
    idx = torch.from_numpy(np.asarray(rows))
    return TapResult(output=None, features={k: v[idx] for k, v in result.features.items()}, num_prefix=result.num_prefix,
                     grid=result.grid, pooled=lambda: result.pooled[idx], attn_fn=lambda layer: result.attention(layer)[idx])


class DefendedPolicy(FailClosedPolicy):
    """A policy behind Bera, with the policy's own interface (``predict``, ``select_action``, ``reset``).

    Reuses the policy's own vision pass: a frame with nothing to erase costs one forward plus the
    scoring; only frames with an erasure get a second pass on the purified image. Fails closed
    (module docstring) on every stage: vision tap, localization, reconstructor, the policy.
    ``last_info`` also carries the counterfactual alarm (:mod:`bera.defense.alarm`): ``alarm``,
    ``backdoor_suspected`` (True / False / None = not judged) and ``alarm_reason``.
    """

    batch_size = 64
    #: take the clean-chunk shortcut (:meth:`_act_clean`); False runs every chunk the general way
    fast_clean = True

    def __init__(self, defender, policy, **fail_closed):
        c = defender.config
        if defender.reads_fusion and not has_fusion(policy):
            raise ValueError(f"frame_fusion reads the policy's fusion states: {type(policy).__name__} has none "
                             "(fuse / logits_from_fused / fusion_states); use frame_fusion=False")
        require_probe(defender)
        super().__init__(policy, **fail_closed)
        self.defender = defender
        #: the temporal prior (bera.defense.temporal), when the config asks for it and the caller names streams
        self.prior = FillPrior(c.temporal_tol) if c.temporal else None
        self._clean_info: dict = {}  # (chunk shape, judged) -> the info its frames share (_nothing)
        if defender.fbl.mu is not None:
            defender.fbl.prepare_bound()  # the clean test's bound, made now rather than on the first frame

    def reset(self) -> None:
        """A new episode: forget every stream's temporal state."""
        if self.prior is not None:
            self.prior.reset()
        super().reset()

    def _image_size(self):
        return self.defender.tap.image_size

    def _validate(self, images, instructions, joints):
        self.defender._check_ready()
        return super()._validate(images, instructions, joints)

    def _blank_info(self, chunk):
        n, m = len(chunk), self.defender.tap.grid[0] * self.defender.tap.grid[1]
        return {"scores": np.full((n, m), np.nan, np.float32), "frame_score": np.full(n, np.nan, np.float32),
                **self._nothing(chunk.shape, judged=False), "purified": chunk.copy()}

    def _act_clean(self, chunk, instr, actions, frames, clock, result, loc) -> dict:
        """A chunk whose every frame is finite with nothing to erase (most clean frames): the tapped
        pass is the policy's own vision pass, so only its action head runs. The info is what the
        general path gives such frames (nothing erased, nothing reused, the alarm not raised)."""
        p, n = self.policy, len(chunk)
        frames.stage = "action"
        fusion = None
        if self.defender.reads_fusion:  # the action and the gate's fusion part from one fusion pass
            with clock("action"):
                actions[:], ratio = self._head(result.output, instr)
            fusion = ~(ratio <= 1.0)
        else:
            ids, mask = p.words.encode(instr)
            dev = result.output.device
            with clock("action"):
                actions[:] = p.decode(p.action_logits(result.output, ids.to(dev), mask.to(dev)))
        if self.prior is not None:
            self.prior.forget(frames.streams)  # nothing erased: no reference to keep
        scores = loc["scores"]  # (brought to numpy when last_info is read)
        med = loc.get("frame_score")
        if med is None and isinstance(scores, Deferred):
            med = Deferred(n, lambda: lower_median(_as_numpy(scores), finite=True))
        elif med is None:
            med = lower_median(scores.cpu().numpy(), finite=True)
        info = {"scores": scores, "frame_score": med, "purified": chunk.copy(), **self._nothing(chunk.shape)}
        if fusion is not None and fusion.any():  # the fusion's states unlike the clean reference: the safe action
            frames.fail(fusion, FRAME_REASON)
            info["frame_alarm"] = fusion
        if self.defender.config.probe:
            info["probe_moved"] = np.zeros(n, bool)
        return info

    def _probe(self, chunk, instr, actions, frames, clock, result, loc, purified, pix, rows) -> tuple[np.ndarray, np.ndarray]:
        """The counterfactual probe (:mod:`bera.defense.probe`) on the unerased frames `rows` (n,) of
        `chunk`, whose own actions are in ``actions[rows]``: each one's top token erased (grown as a
        flagged token) and acted on. Where that moves the action over ``probe_move`` control levels,
        the rebuild's action, mask and pixels become the frame's (``purified``, ``pix`` and
        ``loc["backdoor"]`` updated in place), and the frame gate judges the rebuild as any purified
        frame's (open: the safe action, without further rounds; with ``probe_recheck=False`` the
        rebuild is dropped instead). Elsewhere the frame keeps its own action and counts as not erased. -> ((N,) bool moved, (N,) bool the gate open on a moved rebuild)."""
        d, p, n = self.defender, self.policy, len(chunk)
        mask = probe_mask(loc, rows)  # (n, M) 1 = erase
        sub = [instr[j] for j in rows]
        images, px, bad, _ = d._erase(chunk[rows], _rows(result, rows), {"backdoor": mask}, clock)
        trial = actions[rows].copy()
        opened = np.zeros(len(rows), bool)
        with clock("probe"):
            if d.config.frame_gate and d.config.frame_recheck:
                opened, _ = self._second_pass_gated(images, sub, trial, np.arange(len(rows)))
            else:
                trial[:] = p.predict(images, sub)
        hit = ~bad & d.probe.moved(actions[rows], trial, d.config.probe_move)  # (n,) a rebuild with NaN keeps the frame's own
        if not d.config.probe_recheck:  # a moved rebuild the gate rejects is dropped: the frame keeps its own action
            hit &= ~opened
        moved, recheck = np.zeros(n, bool), np.zeros(n, bool)
        moved[rows[hit]], recheck[rows[hit]] = True, opened[hit]
        actions[rows[hit]] = trial[hit]
        purified[rows[hit]], pix[rows[hit]] = images[hit], px[hit]
        if hit.any():  # (a new mask: the shortcut's one tensor may stand for the three masks of nothing)
            loc["backdoor"] = loc["backdoor"].clone()
            loc["backdoor"][torch.from_numpy(rows[hit])] = mask[torch.from_numpy(hit)]
            loc.pop("empty", None)
        frames.fail(recheck, FRAME_REASON_PURIFIED)
        return moved, recheck

    def _nothing(self, shape: tuple, judged: bool = True) -> dict:
        """The info every frame of a chunk of `shape` (n, H, W, 3) with nothing erased shares:
        masks of nothing, flags of False, and the alarm not raised (`judged`: the frames were
        defended) or not judged ("fell back"). Made once per shape and read-only (a caller that
        writes into ``last_info`` gets an error, never another frame's info)."""
        key = (shape, judged)
        if key not in self._clean_info:
            n, m = shape[0], self.defender.tap.grid[0] * self.defender.tap.grid[1]
            no = np.zeros((n, m), bool)
            alarm = judge_alarm.unerased(self.defender, n) if judged else judge_alarm.blank(n, "fell back")
            info = {"I_anom": no, "I_filter": no, "I_backdoor": no, "pixel_mask": np.zeros(shape[:3], bool),
                    "erased": np.zeros(n, bool), "fill_reused": np.zeros(n, bool), "frame_alarm": np.zeros(n, bool),
                    "frame_alarm_purified": np.zeros(n, bool), **alarm}
            for v in info.values():
                v.flags.writeable = False
            self._clean_info[key] = info
        return self._clean_info[key]

    def _head(self, tokens: torch.Tensor, instr: list) -> tuple[np.ndarray, np.ndarray | None]:
        """tokens: (n, T, d) the tapped pass's tower output -> ((n, D) the policy's actions from its
        action head (the tapped pass is the policy's own vision pass), (n,) the frame gate's fusion
        part over its threshold with ``frame_fusion``, else None)."""
        p = self.policy
        if self.defender.reads_fusion:
            logits, states = fused_readout(p, tokens, instr)
            return p.decode(logits), self.defender.frame_ratio(states)
        ids, mask = p.words.encode(instr)
        dev = tokens.device
        return p.decode(p.action_logits(tokens, ids.to(dev), mask.to(dev))), None

    def _second_pass_gated(self, images: np.ndarray, instr: list, actions: np.ndarray, rows: np.ndarray,
                           localize: bool = False) -> tuple[np.ndarray, object]:
        """The second pass on purified `images` (n, H, W, 3) through the tap, their actions written
        to ``actions[rows]`` -> ((n,) bool: the frame gate open on them (bera.defense.frame), the
        pass's TapResult). `localize`: the pass also keeps FBL's blocks (another erasure round reads them)."""
        d, p = self.defender, self.policy
        if localize:  # what another round's localization reads (AFM's attention with use_afm)
            r = d.tap.run(p.preprocess(images), d.run_layers, d.afm.layers if d.config.use_afm else ())
        else:
            r = d.tap.run(p.preprocess(images), d.frame_layers, ())
        ratio = None
        if isinstance(r.output, torch.Tensor) and hasattr(p, "action_logits"):
            actions[rows], ratio = self._head(r.output, instr)
        else:  # a tower whose output the policy cannot go on from: its own pass too
            actions[rows] = p.predict(images, instr)
        over = d.config.frame_recheck_ratio
        alarm = d.frame_alarm(r.features, over)
        return (alarm if ratio is None else alarm | ~(ratio <= over)), r

    def _rounds(self, chunk, instr, actions, frames, clock, result, loc, purified, pix, redo) -> np.ndarray:
        """The gated second pass on the purified frames `redo` (indices into `chunk`), then up to
        ``erase_rounds - 1`` more rounds where the gate opens on a purified frame (BeraConfig.erase_rounds):
        FBL on that frame's own pass flags what the last mask left, the union is erased from the
        input frame (`purified`, `pix` and ``loc["backdoor"]`` updated in place) and acted on.
        -> (N,) bool, the gate open on a frame's last purified image (its safe action: nothing new
        to erase, or the last round's rebuild still unlike the clean reference)."""
        d = self.defender
        rounds = d.config.erase_rounds
        recheck = np.zeros(len(chunk), bool)
        rows, images = redo, purified[redo]
        for k in range(rounds):
            frames.stage = "second pass" if k == 0 else f"second pass, round {k + 1}"
            with clock("second_pass"):
                opened, second = self._second_pass_gated(images, [instr[j] for j in rows], actions, rows, localize=k + 1 < rounds)
            recheck[rows] = opened
            if k + 1 == rounds or not opened.any():
                break
            frames.check_time()  # (another round over the budget: the whole chunk's safe action)
            frames.stage = f"erasure round {k + 2}"
            sel = np.flatnonzero(opened)  # the purified frames still unlike the clean reference
            with clock("scores"):
                again = d._localize(_rows(second, sel), deferred=True)["backdoor"]  # (k, M) on those purified frames
            before = loc["backdoor"][torch.from_numpy(rows[sel])]
            grow = (again & ~before).any(dim=1).numpy()  # something flagged beside the last mask
            if not grow.any():
                break
            rows = rows[sel[grow]]
            mask = before[torch.from_numpy(grow)] | again[torch.from_numpy(grow)]
            images, pix[rows], bad, _ = d._erase(chunk[rows], _rows(result, rows), {"backdoor": mask}, clock)  # (timed as reconstructor)
            loc["backdoor"][torch.from_numpy(rows)] = mask
            purified[rows] = images
            if bad.any():  # a rebuild with NaN / Inf: the safe action, never the frame's own
                frames.fail(np.isin(np.arange(len(chunk)), rows[bad]), "non-finite reconstructed pixels (reconstructor)")
                rows, images = rows[~bad], images[~bad]
                if not len(rows):
                    break
        return recheck

    def _act(self, chunk, instr, actions, frames, clock):
        d, p = self.defender, self.policy
        frames.stage = "vision"
        with clock("vision"):
            result = d.tap.run(p.preprocess(chunk), d.run_layers, d.afm.layers)
        frames.check_time()
        frames.stage = "localization"
        loc = d.localize(result, clock, deferred=self.fast_clean)
        gate = loc.get("frame_alarm")  # (B,) the frame gate (bera.defense.frame), when on
        gate = gate if gate is not None and gate.any() else None
        asked = probe_rows(d, loc) if d.config.probe else None  # (B,) the frames the probe asks about
        asked = asked if asked is not None and asked.any() else None
        if (self.fast_clean and frames.all_ok and gate is None and asked is None and _nothing_to_erase(loc)
                and isinstance(result.output, torch.Tensor) and hasattr(p, "action_logits")):
            return self._act_clean(chunk, instr, actions, frames, clock, result, loc)
        frames.fail(loc["nonfinite"], "non-finite FBL scores or AFM saliency (localization)")
        frames.check_time()
        frames.stage = "erasure"
        ok = frames.ok
        if not ok.all():
            loc["backdoor"][torch.from_numpy(~ok)] = False  # nothing to rebuild for a frame that fell back
        purified, pix, bad, reused = d._erase(chunk, result, loc, clock, self.prior, frames.streams)
        frames.fail(bad, "non-finite reconstructed pixels (reconstructor)")
        frames.check_time()
        erased = pix.any(axis=(1, 2))
        if gate is not None:  # unlike the clean reference, and nothing erased: the safe action, never the frame's own
            frames.fail(gate & ~erased, FRAME_REASON)
        keep = np.flatnonzero(frames.ok & ~erased)
        if len(keep) and isinstance(result.output, torch.Tensor) and hasattr(p, "action_logits"):
            # nothing to erase: the tapped pass is the policy's own vision pass
            frames.stage = "action"
            tokens = result.output if len(keep) == len(chunk) else result.output[keep]
            with clock("action"):
                actions[keep], ratio = self._head(tokens, [instr[j] for j in keep])
            if ratio is not None:  # the gate's fusion part (frame_fusion): open, the safe action
                fusion = np.zeros(len(chunk), bool)
                fusion[keep] = ~(ratio <= 1.0)
                frames.fail(fusion, FRAME_REASON)
                gate = fusion if gate is None else gate | fusion
        elif len(keep):  # a policy that cannot go on from the tapped pass (e.g. a Hugging Face tower's output)
            frames.stage = "action"
            with clock("action"):
                actions[keep] = p.predict(chunk[keep], [instr[j] for j in keep])
        moved = np.zeros(len(chunk), bool)  # (N,) the probe's rebuild acted on (bera.defense.probe)
        recheck = np.zeros(len(chunk), bool)  # (N,) the frame gate open on the purified image
        if asked is not None and (asked & frames.ok & ~erased).any():
            frames.stage = "probe"
            moved, recheck = self._probe(chunk, instr, actions, frames, clock, result, loc, purified, pix,
                                         np.flatnonzero(asked & frames.ok & ~erased))
        redo = np.flatnonzero(frames.ok & erased)
        if len(redo):
            frames.stage = "second pass"
            if d.config.frame_gate and d.config.frame_recheck:  # (its passes timed as second_pass, each round's own work apart)
                recheck |= self._rounds(chunk, instr, actions, frames, clock, result, loc, purified, pix, redo)
                frames.fail(recheck, FRAME_REASON_PURIFIED)
            else:
                with clock("second_pass"):
                    actions[redo] = p.predict(purified[redo], [instr[j] for j in redo])
        info = {**d._info(loc, pix), "purified": purified, "fill_reused": reused}
        if gate is not None:
            info["frame_alarm"] = gate
        info["frame_alarm_purified"] = recheck
        if d.config.probe:
            info["probe_moved"] = moved
        if not frames.ok.all():
            info["purified"][~frames.ok] = chunk[~frames.ok]  # a frame that fell back was not purified
        if self.prior is not None:
            self.prior.update(frames.streams, chunk, pix, purified, reused, frames.ok)
        frames.stage = "alarm"  # a verdict only (bera.defense.alarm): it never changes an action
        info.update(judge_alarm.judge(d, p, result, chunk, instr, actions, erased | moved, frames.ok))
        return info
