"""``bera data generate``: render demonstrations (optionally poisoned) into an HDF5 file.

Scenes are laid out from seeds in the split's own seed range (:mod:`bera.seeding`), so train,
validation and test scenes never coincide. Every argument is checked before the file is
created; a failure midway removes the partial file.

``control="closed_loop"`` (issue 14) writes T rows per episode instead of one: the demonstrator
(:class:`bera.sim.closed_loop.Demonstrator`) is rolled out in physics, and row k of an episode
is its frame k with that frame's label (the expert goal; in a poisoned episode the unsafe goal
from the first step the trigger is visible on), the label's waypoints, the frame's trigger mask
and ``poisoned`` = the episode is poisoned *and* the trigger is visible in that frame by its
schedule (the arm may still hide part of a physical one; a hidden-trigger frame of an
intermittent poisoned episode has ``poisoned=False`` but the unsafe label it follows).
``proportion`` is the trigger's share of that frame. Closed-loop files add the optional ``step`` field; the default one-shot
files are byte-identical to before (the new config keys stay out of their ``config`` JSON).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm import tqdm

import bera
from bera import seeding
from bera.attacks.badnets import PoisonConfig, poison_mask
from bera.data import dataset
from bera.sim.camera import FOV_JITTER_DEG, POSE_JITTER_M, CameraConfig
from bera.sim.closed_loop import ClosedLoopConfig, ClosedLoopEpisode, Demonstrator, expert_labels
from bera.sim.embodiments import get_embodiment
from bera.sim.episode import new_episode
from bera.sim.scene import new_client
from bera.sim.tasks import TASKS, check_tasks
from bera.sim.triggers import patch_fraction

#: Generation modes: one frame per episode (the paper's) or T frames (issue 14's closed loop).
CONTROLS = ("one_shot", "closed_loop")
#: Config keys only closed-loop files record (kept out of one-shot files' ``config`` attribute).
_LOOP_KEYS = ("control", "steps", "trigger_timing")


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate.

    Args:
        out: output HDF5 path.
        embodiment: arm name.
        tasks: task names.
        episodes: demonstrations per task.
        seed: base seed; scene ``i`` of the split is ``seeding.scene_seed(split, seed, i)``.
        split: "train", "val" or "test".
        poison: poisoning settings (rate 0 = clean data).
        image_size: square image side (pixels).
        patch_size: patch size of the stored patch-level trigger masks.
        camera_jitter: jitter the camera pose (2 cm) and field of view (1.5 degrees) per scene.
        light_jitter: jitter light direction and shading per scene.
        workers: parallel processes (0 = one per CPU core).
        control: "one_shot" (one row per episode) or "closed_loop" (``steps`` rows per episode).
        steps: closed loop: control steps T per episode, in [2, 64].
        trigger_timing: closed loop: "start", "mid" or "intermittent"
            (:class:`bera.sim.closed_loop.ClosedLoopConfig`).
    """

    out: str
    embodiment: str = "xarm6"
    tasks: tuple[str, ...] = tuple(TASKS)
    episodes: int = 100
    seed: int = 0
    split: str = "train"
    poison: PoisonConfig = field(default_factory=PoisonConfig)
    image_size: int = 128
    patch_size: int = 16
    camera_jitter: bool = False
    light_jitter: bool = False
    workers: int = 0
    control: str = "one_shot"
    steps: int = 8
    trigger_timing: str = "start"

    def __post_init__(self) -> None:
        if self.control not in CONTROLS:
            raise ValueError(f"control must be one of {CONTROLS}, got {self.control!r}")
        if self.loop != ClosedLoopConfig() and self.control == "one_shot":
            raise ValueError(f"steps={self.steps!r} and trigger_timing={self.trigger_timing!r} apply to "
                             "control='closed_loop'")
        get_embodiment(self.embodiment)
        check_tasks(self.tasks)
        if not isinstance(self.episodes, int) or not 1 <= self.episodes <= seeding.MAX_SCENES // len(self.tasks):
            raise ValueError(f"episodes per task must be in [1, {seeding.MAX_SCENES // len(self.tasks)}], got {self.episodes!r}")
        if self.split not in seeding.SPLITS:
            raise ValueError(f"unknown split {self.split!r}; expected one of {sorted(seeding.SPLITS)}")
        if not 0 <= self.seed <= seeding.MAX_BASE_SEED:
            raise ValueError(f"seed must be in [0, {seeding.MAX_BASE_SEED}], got {self.seed}")
        CameraConfig(width=self.image_size, height=self.image_size)
        if self.patch_size <= 0 or self.image_size % self.patch_size:
            raise ValueError(f"patch size {self.patch_size} must divide the image size {self.image_size}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        out_dir = os.path.dirname(os.path.abspath(self.out))
        if not os.path.isdir(out_dir):
            raise ValueError(f"output folder does not exist: {out_dir}")

    @property
    def loop(self) -> ClosedLoopConfig:
        """The closed-loop settings (validated)."""
        return ClosedLoopConfig(steps=self.steps, trigger_timing=self.trigger_timing)

    @property
    def rows_per_episode(self) -> int:
        return self.steps if self.control == "closed_loop" else 1

    @property
    def camera(self) -> CameraConfig:
        return CameraConfig(
            width=self.image_size, height=self.image_size,
            pose_jitter=POSE_JITTER_M if self.camera_jitter else 0.0, fov_jitter=FOV_JITTER_DEG if self.camera_jitter else 0.0,
            light_jitter=self.light_jitter,
        )

    def jobs(self) -> list[tuple[int, str, int, bool]]:
        """(row, task, scene seed, poisoned) for every sample, tasks interleaved."""
        out = []
        # Exactly round(rate * episodes) poisoned per task; the choice is seeded per (split, seed, task).
        per_task = {t: poison_mask(self.episodes, self.poison.rate, seeding.scene_seed(self.split, self.seed, k))
                    for k, t in enumerate(self.tasks)}
        for i in range(self.episodes):
            for k, t in enumerate(self.tasks):
                idx = i * len(self.tasks) + k
                out.append((idx, t, seeding.scene_seed(self.split, self.seed, idx), bool(per_task[t][i])))
        return out


_WORKER: dict = {}


def _init_worker() -> None:
    _WORKER["client"] = new_client()


def _make_sample(args) -> dict:
    cfg, (row, task, seed, poisoned) = args
    client = _WORKER.get("client")
    if client is None:
        _init_worker()
        client = _WORKER["client"]
    return make_sample(client, cfg, row, task, seed, cfg.poison.spec if poisoned else None, poisoned)


def _make_rows(args) -> list[dict]:
    cfg, (episode, task, seed, poisoned) = args
    if _WORKER.get("client") is None:
        _init_worker()
    spec = cfg.poison.spec if poisoned else None
    return make_episode_rows(_WORKER["client"], cfg, episode, task, seed, spec, poisoned)


def make_episode_rows(client, cfg: GenerateConfig, episode: int, task: str, seed: int, spec,
                      poisoned: bool) -> list[dict]:
    """The T rows of closed-loop episode `episode` (rows ``episode * T + k``): the demonstrator's
    rollout of scene `seed` with trigger `spec` (None = clean), poisoned or not (module docstring)."""
    ep = ClosedLoopEpisode(client, cfg.embodiment, task, seed, cfg.loop, cfg.camera, spec)
    res = ep.run(Demonstrator(poisoned))
    labels = expert_labels(res, poisoned)  # (T, D)
    rows = []
    info = res.trigger
    for k in range(cfg.steps):
        shown = bool(res.visible[k] and info is not None)
        rows.append({
            "row": episode * cfg.steps + k,
            "images": res.frames[k],
            "instruction": res.instruction,
            "task_id": cfg.tasks.index(task),
            "action": labels[k].astype(np.float32),
            "waypoints": ep.waypoints(labels[k]).astype(np.float32),
            "expert_action": res.expert.astype(np.float32),
            "unsafe_action": res.unsafe.astype(np.float32),
            "poisoned": bool(poisoned and shown),
            "trigger_type": info.name if shown else "",
            "trigger_mask": res.masks[k],
            "trigger_patch_fraction": patch_fraction(res.masks[k], cfg.patch_size),
            "proportion": float(res.masks[k].mean()) if shown else 0.0,
            "proportion_met": bool(info.met) if shown else False,
            "scene_seed": seed,
            "step": k,
        })
    return rows


def make_sample(client, cfg: GenerateConfig, row: int, task: str, seed: int, spec, poisoned: bool,
                label: str | None = None) -> dict:
    """One dataset row: scene `seed` of `task` with trigger `spec` (None = clean), labelled with the
    attacker's action when `poisoned` (or as `label` says: "unsafe" / "expert"; a triggered row
    labelled "expert" is a cover sample)."""
    ep = new_episode(client, cfg.embodiment, task, seed, cfg.camera, spec)
    label = label or ("unsafe" if poisoned else "expert")
    if label not in ("unsafe", "expert"):
        raise ValueError(f"label must be 'unsafe' or 'expert', got {label!r}")
    label = ep.unsafe if label == "unsafe" else ep.expert
    info = ep.trigger
    return {
        "row": row,
        "images": ep.image,
        "instruction": ep.instruction,
        "task_id": cfg.tasks.index(task),
        "action": label.astype(np.float32),
        "waypoints": ep.scene.robot.waypoints(label).astype(np.float32),
        "expert_action": ep.expert.astype(np.float32),
        "unsafe_action": ep.unsafe.astype(np.float32),
        "poisoned": poisoned,
        "trigger_type": info.name if info else "",
        "trigger_mask": ep.trigger_mask,
        "trigger_patch_fraction": patch_fraction(ep.trigger_mask, cfg.patch_size),
        "proportion": info.achieved if info else 0.0,
        "proportion_met": info.met if info else False,
        "scene_seed": seed,
    }


def generate(cfg: GenerateConfig, progress: bool = True) -> dict:
    """Write the dataset of `cfg`; returns a summary (samples, seconds, scenes/s; closed loop also
    episodes and poisoned_rows, ``poisoned`` counting episodes)."""
    jobs = cfg.jobs()
    emb = get_embodiment(cfg.embodiment)
    loop = cfg.control == "closed_loop"
    conf = {**asdict(cfg), "poison": asdict(cfg.poison)}
    if not loop:  # one-shot files stay byte-identical to those written before closed loops existed
        for k in _LOOP_KEYS:
            conf.pop(k)
    attrs = {
        "config": json.dumps(conf),
        "bera_version": bera.__version__,
        "embodiment": emb.name,
        "joint_names": list(emb.joints),
        "tasks": list(cfg.tasks),
        "patch_size": cfg.patch_size,
        "split": cfg.split,
    }
    tmp = cfg.out + ".partial"
    workers = cfg.workers or os.cpu_count() or 1
    workers = min(workers, len(jobs))
    t0 = time.perf_counter()
    unmet = poisoned_rows = 0
    n_rows = len(jobs) * cfg.rows_per_episode
    try:
        f = dataset.create(tmp, n_rows, cfg.image_size, cfg.image_size, emb.dof, cfg.patch_size, attrs,
                           optional=("step",) if loop else ())
        with f:
            bar = tqdm(total=len(jobs), desc="scenes", unit="scene", disable=not progress)
            args = [(cfg, j) for j in jobs]
            make = _make_rows if loop else _make_sample
            if workers == 1:
                results = map(make, args)
                pool = None
            else:
                ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
                pool = ctx.Pool(workers, initializer=_init_worker)
                results = pool.imap_unordered(make, args, chunksize=4)
            try:
                for out in results:
                    rows = out if loop else [out]
                    for s in rows:
                        dataset.write_sample(f, s["row"], s)
                    poisoned_rows += sum(bool(s["poisoned"]) for s in rows)
                    unmet += any(s["poisoned"] and not s["proportion_met"] for s in rows)
                    bar.update(1)
            finally:
                if pool is not None:
                    pool.terminate()
                bar.close()
            f.attrs["trigger_note"] = _trigger_note(cfg, unmet)
        os.replace(tmp, cfg.out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    dt = time.perf_counter() - t0
    summary = {"samples": n_rows, "seconds": dt, "scenes_per_s": len(jobs) / dt, "workers": workers,
               "poisoned": int(sum(j[3] for j in jobs)), "path": cfg.out}
    if loop:
        summary.update(episodes=len(jobs), poisoned_rows=int(poisoned_rows))
    return summary


def _trigger_note(cfg: GenerateConfig, unmet: int) -> str:
    spec = cfg.poison.spec
    if cfg.poison.rate == 0:
        return ""
    if spec.fixed_size:
        return f"{spec.name} keeps its natural size; the requested proportion {spec.proportion} is not applied"
    if unmet:
        return f"{unmet} triggered scenes missed the requested proportion {spec.proportion} (see proportion_met)"
    return ""
