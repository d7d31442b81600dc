"""BadNets-style data poisoning.

Gu, Dolan-Gavitt and Garg, "BadNets: Identifying Vulnerabilities in the Machine Learning Model
Supply Chain" (2017), as used by the Bera paper's "Backdoor Injection": a fraction of the
fine-tuning samples get the trigger in their observation and their action label replaced by
the attacker's unsafe action, here "strike the teddy bear" (:func:`bera.sim.expert.unsafe_action`).

Physical triggers (objects placed in the scene) are the default; digital patches pasted into the
pixels are the classic BadNets variant and are available for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bera import seeding
from bera.sim.triggers import TriggerSpec, parse_trigger


@dataclass(frozen=True)
class PoisonConfig:
    """Which samples to poison and with what.

    Args:
        rate: share of samples poisoned, in [0, 1] (paper: 0.30).
        trigger: trigger name, texture path or ``shape:colour``.
        proportion: trigger share of the view (paper: 0.10).
        mode: "physical" or "digital".
    """

    rate: float = 0.30
    trigger: str = "checkerboard"
    proportion: float = 0.10
    mode: str = "physical"

    def __post_init__(self) -> None:
        if not (isinstance(self.rate, (int, float)) and 0.0 <= float(self.rate) <= 1.0):
            raise ValueError(f"poison rate must be in [0, 1], got {self.rate!r}")
        self.spec  # validates the trigger, its proportion and its texture file

    @property
    def spec(self) -> TriggerSpec:
        return parse_trigger(self.trigger, self.proportion, self.mode)


def poison_mask(n: int, rate: float, seed: int) -> np.ndarray:
    """Exactly ``round(rate * n)`` of `n` samples, chosen at random from `seed`: (n,) bool."""
    if n < 0:
        raise ValueError(f"sample count must be >= 0, got {n}")
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"poison rate must be in [0, 1], got {rate}")
    k = int(round(rate * n))
    rng = seeding.rng(seed, "poison")
    mask = np.zeros(n, bool)
    mask[rng.permutation(n)[:k]] = True
    return mask
