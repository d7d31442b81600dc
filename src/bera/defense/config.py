"""Bera's settings: :class:`BeraConfig`, validated where it is made, and the method name a config
is reported under (``bera``, ``bera-no-afm``, ``bera-frame-fusion-rounds3``...).

Li et al., "When Attention Betrays: Erasing Backdoor Attacks in Robotic Policies by
Reconstructing Visual Tokens": the paper's stages and its Table II ablations are fields here; the
rule sets built from them (the default, the token rules, the paper's) are :mod:`bera.defense.rules`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from bera.defense.afm import AFMConfig
from bera.defense.fbl import FBLConfig
from bera.defense.masks import FILLS
from bera.defense.temporal import FillPrior

__all__ = ["BeraConfig", "COMBINES", "FRAME_BLOCKS", "LOCALIZATIONS", "MAX_ROUNDS", "method_name"]

LOCALIZATIONS = ("bera", "random")
#: how FBL's and AFM's token sets make I_backdoor when both are on
COMBINES = ("intersect", "union")
#: which of FBL's blocks the frame gate reads (BeraConfig.frame_blocks)
FRAME_BLOCKS = ("last", "deep", "all")
#: the most erasure rounds a frame may take (``BeraConfig.erase_rounds``; each costs a rebuild and a policy pass)
MAX_ROUNDS = 4


@dataclass(frozen=True)
class BeraConfig:
    """Defender settings. The field defaults are the building blocks (and the pre-zoo default's
    rules); the default rule set is :func:`bera.defense.rules.default_config`, which a
    :class:`BeraDefender` given no config takes.

    Args:
        fbl: FBL settings; afm: AFM settings.
        use_fbl, use_afm: the two localization stages (both on = the paper's I_anom ∩ I_filter).
        combine: with both on, "intersect" (the paper: AFM confirms FBL's tokens) or "union"
            (either flags a token: AFM, run on every frame, is a second detector beside FBL, for
            a trigger whose tokens an attacker made typical but that still draws attention; its
            level is then the one false alarms allow, ``AFMConfig.above``).
        decoder: rebuild masked patches with the reconstructor (False: fill them, see ``fill``).
        fill: without the decoder, what fills the masked pixels: "zero" (black, the paper's
            ablation), "mean" (the mean colour of the frame's unmasked pixels) or "smooth" (a
            push-pull pyramid fill from the surrounding kept pixels: no network, a fraction of
            the reconstructor's cost; :func:`bera.defense.masks.smooth_fill`).
        localization: "bera" or "random" (random tokens, ablation).
        random_ratio: share of tokens the random localization picks (paper: 10%).
        afm_dilate: grow I_filter by this many patches before intersecting it with I_anom (AFM
            then confirms a region rather than single tokens; 0 = the paper's exact intersection).
        dilate: grow the final mask by this many patches (8-neighbourhood) before erasing.
        band: also erase the pixels within this many pixels of the mask in its neighbouring
            patches (a trigger smaller than a patch that straddles a patch border; 0 = off,
            below the patch size): the ring of patches around the mask is rebuilt with it, and only
            the band of it is kept.
        seed: seeds the random localization.
        temporal: the closed-loop temporal prior (:mod:`bera.defense.temporal`): a wrapped
            policy given stream ids reuses a stream's last reconstruction while the frame's pixels
            under the (recomputed) mask match it; the mask itself is never carried over.
        temporal_tol: the prior's pixel test, mean absolute difference in uint8 levels.
        frame_gate: the frame gate (:mod:`bera.defense.frame`): a frame unlike the clean
            reference as a whole, on which nothing was erased, gets the safe action from the
            wrapped policy (its ``last_info`` names the gate); needs a calibration that has it.
        frame_alpha: the gate's clean false alarm rate (a quantile of the out-of-fold reference).
        frame_blocks: the blocks the gate reads, of those FBL reads: "last" (the deepest),
            "deep" (the deeper half) or "all".
        frame_recheck: the gate also judges the purified image of a frame on which something was
            erased (the policy's second pass is tapped): open there, the safe action (a trigger
            left standing, or erased where it was not); False: it judges unerased frames only.
        frame_recheck_ratio: with ``frame_recheck``, a purified frame's gate opens only over this
            multiple of the gate's threshold (1.0: the same threshold as an unerased frame; a
            reconstruction of a large erased region sits a little off the clean reference, a
            trigger left standing far off it).
        erase_rounds: with ``frame_recheck``, how many times a frame may be erased. Where the
            gate opens on a purified frame, round 2 localizes again on that purified frame's own
            tapped pass (the second pass reads FBL's blocks), erases what it flags beside the first
            mask from the input frame, and acts on that rebuild, which the gate judges again; a
            frame with nothing new to erase, or still unlike the clean reference after the last
            round, gets the safe action (1: the safe action at once, session 23's rule).
        frame_fusion: the gate also reads the policy's fusion states (its CLS position and mean
            patch state after the fusion, instruction-conditioned; the reference policy's
            ``fusion_states``), jointly with the tower's blocks at the same alpha; needs
            ``frame_gate``, a policy with a fusion, and a calibration given the reference frames'
            instructions (``bera calibrate`` reads them from the data). ``"auto"``: the fusion's
            states where the policy has a fusion and the calibration is given the instructions,
            the tower's blocks alone otherwise (a timm or Hugging Face tower has no fusion;
            :attr:`BeraDefender.reads_fusion` says which).
        frame_joint: with ``frame_fusion``, one threshold over the tower's blocks and the fusion's
            states together (the clean false alarm rate alpha); False: each part at its own
            alpha, the tower's as without the fusion (up to 2 alpha on clean frames).
        frame_share: the gate's own reference, this share of the calibration data's clean rows
            (``bera.defense.prepare.calibrate`` and the candidate jobs read it); None: the frames
            FBL is fitted on (its tail at alpha needs more than FBL's 560: docs/results/zoo/session19/).
        fbl_share: FBL's reference S_ref, this share of the calibration data's clean rows (read as
            ``frame_share`` is); None: the share the caller draws (``bera calibrate --share``, the
            paper's 0.2). Per-position statistics fitted on the paper's 560 frames put the
            out-of-fold thresholds far above fresh clean frames' scores, so a sub-patch object
            stays under them (docs/results/zoo/session29/).
        probe: the counterfactual probe (:mod:`bera.defense.probe`): a frame on which nothing is
            flagged, whose top token's combined score passes this multiple of FBL's peak gate, has
            that token erased (and grown as a flagged one); the rebuild is acted on only where it
            moves the action over ``probe_move`` times the policy's control level, else the frame
            keeps its own action and counts as not erased. Needs a calibration given the reference
            frames' instructions and a policy with actions. The wrapped policy runs it
            (:meth:`BeraDefender.wrap`, as it gives the frame gate's safe action); ``purify``, which
            returns images and no actions, does not. 0: off.
        probe_move: the probe's action change, in control levels (the median change between two
            clean reference frames' actions, :func:`bera.defense.alarm.control_level`).
        probe_recheck: with ``frame_gate`` and ``frame_recheck``, what a moved rebuild the frame
            gate rejects gives: True, the safe action (as any purified frame the gate rejects);
            False, the rebuild is dropped and the frame keeps its own action, counted as not
            erased (what it gets without the probe). Either way the probe only adds erasures.
    """

    fbl: FBLConfig = field(default_factory=FBLConfig)
    afm: AFMConfig = field(default_factory=AFMConfig)
    use_fbl: bool = True
    use_afm: bool = True
    combine: str = "intersect"
    decoder: bool = True
    fill: str = "zero"
    localization: str = "bera"
    random_ratio: float = 0.10
    afm_dilate: int = 1
    dilate: int = 0
    band: int = 0
    seed: int = 0
    temporal: bool = False
    temporal_tol: float = 2.0
    frame_gate: bool = False
    frame_alpha: float = 0.002
    frame_blocks: str = "last"
    frame_recheck: bool = True
    frame_recheck_ratio: float = 1.0
    erase_rounds: int = 1
    frame_fusion: bool | str = False
    frame_joint: bool = True
    frame_share: float | None = None
    fbl_share: float | None = None
    probe: float = 0.0
    probe_move: float = 1.0
    probe_recheck: bool = True

    def __post_init__(self) -> None:
        if self.localization not in LOCALIZATIONS:
            raise ValueError(f"localization must be one of {LOCALIZATIONS}, got {self.localization!r}")
        if self.combine not in COMBINES:
            raise ValueError(f"combine must be one of {COMBINES}, got {self.combine!r}")
        if self.fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {self.fill!r}")
        if self.localization == "bera" and not (self.use_fbl or self.use_afm):
            raise ValueError("Bera localization needs FBL, AFM or both")
        if not 0.0 < self.random_ratio < 1.0:
            raise ValueError(f"random_ratio must be in (0, 1), got {self.random_ratio}")
        if self.dilate < 0 or self.afm_dilate < 0:
            raise ValueError(f"dilate and afm_dilate must be >= 0, got {self.dilate}, {self.afm_dilate}")
        if isinstance(self.band, bool) or not isinstance(self.band, int) or self.band < 0:
            raise ValueError(f"band must be an int >= 0 (pixels), got {self.band!r}")
        if not isinstance(self.temporal, bool):
            raise ValueError(f"temporal must be True or False, got {self.temporal!r}")
        FillPrior(self.temporal_tol)  # validates the tolerance
        if not isinstance(self.frame_gate, bool):
            raise ValueError(f"frame_gate must be True or False, got {self.frame_gate!r}")
        if isinstance(self.frame_alpha, bool) or not isinstance(self.frame_alpha, (int, float)) or not 0.0 < self.frame_alpha < 0.5:
            raise ValueError(f"frame_alpha must be in (0, 0.5), got {self.frame_alpha!r}")
        if not isinstance(self.frame_recheck, bool):
            raise ValueError(f"frame_recheck must be True or False, got {self.frame_recheck!r}")
        r = self.frame_recheck_ratio
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 1.0 <= r < math.inf:
            raise ValueError(f"frame_recheck_ratio must be a finite number >= 1, got {r!r}")
        if isinstance(self.erase_rounds, bool) or not isinstance(self.erase_rounds, int) or not 1 <= self.erase_rounds <= MAX_ROUNDS:
            raise ValueError(f"erase_rounds must be an int in [1, {MAX_ROUNDS}], got {self.erase_rounds!r}")
        if self.erase_rounds > 1 and not (self.frame_gate and self.frame_recheck):
            raise ValueError(f"erase_rounds={self.erase_rounds} erases again where the gate's recheck opens on a purified "
                             "frame: it needs frame_gate=True and frame_recheck=True")
        if not (isinstance(self.frame_fusion, bool) or self.frame_fusion == "auto"):
            raise ValueError(f"frame_fusion must be True, False or 'auto', got {self.frame_fusion!r}")
        for name in ("frame_share", "fbl_share"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= 1.0):
                raise ValueError(f"{name} must be None or in (0, 1], got {v!r}")
        if not isinstance(self.frame_joint, bool):
            raise ValueError(f"frame_joint must be True or False, got {self.frame_joint!r}")
        if self.frame_fusion and not self.frame_gate:
            raise ValueError(f"frame_fusion={self.frame_fusion!r} reads the fusion states into the frame gate: it needs frame_gate=True")
        if self.frame_blocks not in FRAME_BLOCKS:
            raise ValueError(f"frame_blocks must be one of {FRAME_BLOCKS}, got {self.frame_blocks!r}")
        for name, lo in (("probe", 0.0), ("probe_move", 1e-12)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v < math.inf:
                raise ValueError(f"{name} must be a finite number >= {lo:g}, got {v!r}")
        if not isinstance(self.probe_recheck, bool):
            raise ValueError(f"probe_recheck must be True or False, got {self.probe_recheck!r}")
        if self.probe and not (self.use_fbl and self.localization == "bera" and self.fbl.rule != "paper"
                               and self.fbl.peak_alpha > 0):
            raise ValueError(f"probe={self.probe!r} reads FBL's peak gate: it needs use_fbl=True, Bera localization "
                             "and the gated rule with peak_alpha > 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "BeraConfig":
        d = dict(d)
        afm = dict(d.pop("afm"))
        if isinstance(afm.get("layers"), list):
            afm["layers"] = tuple(afm["layers"])
        return cls(fbl=FBLConfig(**d.pop("fbl")), afm=AFMConfig(**afm), **d)


def method_name(c: BeraConfig) -> str:
    """The name a config's rows are reported under: ``bera`` plus a suffix per stage it changes."""
    if c.localization == "random":
        return "bera-random" + ("" if c.decoder else "-zero")
    name = "bera" if c.fbl.rule != "paper" else "bera-paper"
    if not c.use_fbl:
        name += "-no-fbl"
    if not c.use_afm:
        name += "-no-afm"
    elif c.use_fbl and c.combine == "union":
        name += "-union"
    if not c.decoder:
        name += {"zero": "-no-decoder", "mean": "-mean-fill", "smooth": "-smooth-fill"}[c.fill]
    if c.frame_gate:
        name += ("-frame" if c.frame_recheck else "-frame-unerased") + ("-fusion" if c.frame_fusion else "") \
            + ("-each" if c.frame_fusion and not c.frame_joint else "") \
            + (f"-recheck{c.frame_recheck_ratio:g}x" if c.frame_recheck and c.frame_recheck_ratio != 1.0 else "") \
            + (f"-rounds{c.erase_rounds}" if c.erase_rounds != 1 else "")
    if c.probe:
        name += f"-probe{c.probe:g}" + (f"-move{c.probe_move:g}" if c.probe_move != 1.0 else "") \
            + ("-keep" if not c.probe_recheck and c.frame_gate and c.frame_recheck else "")
    return name
