"""Build the served predictor from checkpoints and run the app under uvicorn."""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ServeConfig:
    """What ``bera serve`` runs.

    Args:
        policy: policy checkpoint folder.
        defense: a registered defense (``bera.defense.registry.available()``) or "none".
        defense_dir: the defense's folder (reconstructor, calibration).
        reference: dataset with clean rows, for the baselines that need one.
        knobs: a baseline's settings.
        host: address to listen on (default loopback only).
        port: TCP port.
        max_batch, max_wait_ms, max_queue: see :class:`bera.serve.batching.BatchConfig`.
        time_budget_s: per-frame budget of the defense (None = off; past it: the safe action).
        safe_action: (D,) joints held when the defense fails and the caller sent no joints
            (None = the embodiment's home).
        request_timeout_s: a frame not answered by then gets the safe action.
        max_body_bytes: largest request body.
        device: "cpu", "cuda" or "auto".
        threads: torch CPU threads (0 = torch's default).
    """

    policy: str
    defense: str = "bera"
    defense_dir: str | None = None
    reference: str | None = None
    knobs: dict | None = None
    host: str = "127.0.0.1"
    port: int = 8765
    max_batch: int = 16
    max_wait_ms: float = 5.0
    max_queue: int = 1024
    time_budget_s: float | None = None
    safe_action: tuple[float, ...] | None = None
    request_timeout_s: float = 30.0
    max_body_bytes: int = 8 << 20
    device: str = "cpu"
    threads: int = 0

    def __post_init__(self) -> None:
        from bera.defense.registry import available
        from bera.serve.batching import BatchConfig

        if not isinstance(self.policy, str) or not self.policy:
            raise ValueError(f"policy must be a checkpoint folder, got {self.policy!r}")
        if self.defense not in available():
            raise ValueError(f"unknown defense {self.defense!r}; available: {', '.join(available())}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"port must be an int in [0, 65535], got {self.port!r}")
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host must be an address, got {self.host!r}")
        BatchConfig(self.max_batch, self.max_wait_ms, self.max_queue)
        for name in ("request_timeout_s", "time_budget_s"):
            v = getattr(self, name)
            if v is None and name == "time_budget_s":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number of seconds > 0, got {v!r}")
        if isinstance(self.max_body_bytes, bool) or not isinstance(self.max_body_bytes, int) or self.max_body_bytes < 1024:
            raise ValueError(f"max_body_bytes must be an int >= 1024, got {self.max_body_bytes!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"threads must be an int >= 0, got {self.threads!r}")
        if self.safe_action is not None:
            a = np.asarray(self.safe_action, dtype=np.float64)
            if a.ndim != 1 or not np.isfinite(a).all():
                raise ValueError(f"safe_action must be a list of finite joint values, got {self.safe_action!r}")

    @property
    def batch(self):
        from bera.serve.batching import BatchConfig

        return BatchConfig(self.max_batch, self.max_wait_ms, self.max_queue)


def load_predictor(cfg: ServeConfig):
    """(the fail-closed predictor, metadata for ``/health``) for `cfg`, warmed up on one frame."""
    import torch

    from bera.defense.base import NoDefense
    from bera.defense.fail_closed import FailClosedPolicy
    from bera.defense.registry import build_defense, reference_for, runner
    from bera.policies.checkpoint import load_policy, resolve_device

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if not os.path.isdir(cfg.policy):
        raise FileNotFoundError(f"policy checkpoint folder not found: {cfg.policy}")
    policy, meta = load_policy(cfg.policy, resolve_device(cfg.device))
    reference = reference_for(cfg.defense, cfg.reference, meta)
    defense = build_defense(cfg.defense, policy, cfg.defense_dir, policy.device, reference, cfg.knobs)
    fail = {"on_error": "hold", "time_budget_s": cfg.time_budget_s, "safe_action": cfg.safe_action}
    if isinstance(defense, NoDefense):
        predictor = FailClosedPolicy(policy, **fail)
        predictor.name = "none"
    else:
        predictor, _ = runner(defense, policy, **fail)
        predictor.name = cfg.defense
    if predictor.safe_action is None:
        raise ValueError(f"the policy's embodiment home does not fit its {predictor.dof} joints: give --safe-action")
    size = predictor._image_size() or (policy.config.image_size,) * 2
    predictor.predict(np.full((1, *size, 3), 128, np.uint8), ["go"])  # warm-up: the first pass is slow
    info = {"policy": os.path.abspath(cfg.policy), "policy_sha256": meta.get("sha256"), "defense": predictor.name,
            "defense_dir": os.path.abspath(cfg.defense_dir) if cfg.defense_dir else None,
            "embodiment": getattr(policy.config, "embodiment", None)}
    return predictor, info


def serve(cfg: ServeConfig, log_level: str = "warning") -> None:
    """Load the models and serve until interrupted (Ctrl-C / SIGTERM)."""
    import uvicorn

    from bera.serve.app import create_app

    t0 = time.perf_counter()
    predictor, meta = load_predictor(cfg)
    app = create_app(predictor, cfg.batch, meta, cfg.request_timeout_s, cfg.max_body_bytes)
    print(f"bera serve: {meta['defense']} in front of {cfg.policy}, loaded in {time.perf_counter() - t0:.1f} s; "
          f"listening on http://{cfg.host}:{cfg.port} (POST /act, GET /health, GET /metrics)", file=sys.stderr, flush=True)
    uvicorn.run(app, host=cfg.host, port=cfg.port, log_level=log_level, access_log=False)
