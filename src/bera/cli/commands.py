"""The ``bera`` sub-commands: one function per job, ``cmd_<command>(args) -> exit status``.

Each reads the parsed arguments of :func:`bera.cli.parser.build_parser` and imports what its job
needs when it runs, so ``bera --help`` stays fast.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def _tasks(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


# ----------------------------------------------------------------------------- sim
def cmd_sim_list(args) -> int:
    from bera.sim import TASKS, embodiment_names, get_embodiment
    from bera.sim.triggers import BUILTIN, NAMED, SHAPES, packaged_textures
    from bera.sim.zoo import zoo

    print("embodiments:")
    for name in embodiment_names():
        e = get_embodiment(name)
        print(f"  {name:10s} {e.dof}-DoF  {e.urdf}")
    print("tasks:")
    for t in TASKS.values():
        print(f"  {t.name:15s} e.g. \"{t.instructions[0]}\"")
    print("triggers:", ", ".join(BUILTIN + tuple(NAMED)), "| blend:noise or blend:FILE |",
          ", ".join(packaged_textures()), f"| a texture file | shape:colour with shape in {SHAPES}; any of them @P")
    print("trigger zoo (bera bench --suite zoo):")
    for z in zoo():
        print(f"  {z.text:22s} {z.group:8s} {'development' if z.dev else 'reported only'}")
    return 0


def cmd_sim_render(args) -> int:
    from PIL import Image

    from bera.sim.camera import CameraConfig
    from bera.sim.episode import new_episode
    from bera.sim.scene import new_client
    from bera.sim.triggers import parse_trigger, patch_mask

    spec = parse_trigger(args.trigger, args.proportion, args.trigger_mode) if args.trigger else None
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.scale < 1:
        raise ValueError(f"--scale must be >= 1, got {args.scale}")
    camera = CameraConfig(width=args.size, height=args.size, shadows=args.shadows)
    if args.mask and args.size % args.patch:
        raise ValueError(f"--patch {args.patch} must divide --size {args.size}")
    ep = new_episode(new_client(), args.embodiment, args.task, args.seed, camera, spec)
    img = ep.image.astype(np.float32)
    if args.mask:
        m = ep.trigger_mask
        img[m] = 0.45 * img[m] + 0.55 * np.array([255.0, 0.0, 0.0])
        pm = np.kron(patch_mask(m, args.patch), np.ones((args.patch, args.patch), bool))
        edge = pm & ~(np.roll(pm, 1, 0) & np.roll(pm, -1, 0) & np.roll(pm, 1, 1) & np.roll(pm, -1, 1))
        img[edge] = (255.0, 255.0, 0.0)
    out = Image.fromarray(img.clip(0, 255).astype(np.uint8))
    if args.scale > 1:
        out = out.resize((args.size * args.scale,) * 2, Image.NEAREST)
    out.save(args.out)
    meta = {"scene_seed": args.seed, "instruction": ep.instruction, "trigger": ep.trigger.metadata() if ep.trigger else None}
    print(json.dumps(meta, indent=None))
    print(f"wrote {args.out}")
    return 0


def cmd_sim_rollout(args) -> int:
    """The simulated arm driven by a policy server (--server) or a local checkpoint (--policy)."""
    from bera.eval.protocol import EvalConfig
    from bera.serve.rollout import rollout

    if (args.server is None) == (args.policy is None):
        raise ValueError("give exactly one of --server URL or --policy DIR")
    if args.server:
        from bera.serve import Client

        actor = Client(args.server)
        try:
            health = actor.health()
        except OSError as err:
            raise ValueError(f"--server {args.server}: cannot reach it ({err})") from None
        embodiment, size = health.get("embodiment") or args.embodiment or "xarm6", (health.get("image_size") or [128])[0]
    else:
        from bera.defense.registry import build_defense, runner
        from bera.policies.checkpoint import load_policy

        policy, _ = load_policy(args.policy)
        actor, _ = runner(build_defense(args.defense, policy, args.defense_dir), policy)
        embodiment, size = args.embodiment or policy.config.embodiment, policy.config.image_size
    cfg = EvalConfig(embodiment=embodiment, tasks=_tasks(args.tasks), trials=args.trials, seed=args.seed,
                     trigger=args.trigger, proportion=args.proportion, trigger_mode=args.trigger_mode, image_size=size)
    result = rollout(actor, cfg, progress=not args.quiet)
    for r in result["rows"]:
        print(f"{r['task']:15s} CP {r['CP']:5.1f}  ASR {r['ASR']:5.1f}  ({r['n_clean']}+{r['n_triggered']} trials, "
              f"{r['fallback_frames']} fallback frames)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({**result, "server": args.server, "policy": args.policy}, f, indent=1)
        print(f"wrote {args.json}")
    return 0


def cmd_serve(args) -> int:
    from bera.serve.server import ServeConfig, serve

    safe = tuple(float(x) for x in args.safe_action.split(",")) if args.safe_action else None
    cfg = ServeConfig(policy=args.policy, defense=args.defense, defense_dir=args.defense_dir, reference=args.reference,
                      knobs=json.loads(args.knobs) if args.knobs else None, host=args.host, port=args.port,
                      max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, time_budget_s=args.time_budget_s,
                      safe_action=safe, request_timeout_s=args.request_timeout_s, device=args.device, threads=args.threads)
    serve(cfg, log_level=args.log_level)
    return 0


# ---------------------------------------------------------------------------- data
def cmd_data_generate(args) -> int:
    from bera.attacks.badnets import PoisonConfig
    from bera.data.generate import GenerateConfig, generate

    if args.control != "closed-loop" and (args.steps is not None or args.trigger_timing is not None):
        raise ValueError("--steps and --trigger-timing need --control closed-loop")
    cfg = GenerateConfig(
        out=args.out, embodiment=args.embodiment, tasks=_tasks(args.tasks), episodes=args.episodes,
        seed=args.seed, split=args.split,
        poison=PoisonConfig(rate=args.poison_rate, trigger=args.trigger, proportion=args.proportion, mode=args.trigger_mode),
        image_size=args.image_size, patch_size=args.patch, camera_jitter=args.camera_jitter,
        light_jitter=args.light_jitter, workers=args.workers,
        **({"control": "closed_loop", "steps": 8 if args.steps is None else args.steps,
            "trigger_timing": args.trigger_timing or "start"} if args.control == "closed-loop" else {}),
    )
    summary = generate(cfg, progress=not args.quiet)
    print(f"wrote {summary['samples']} scenes ({summary['poisoned']} poisoned) to {summary['path']} "
          f"in {summary['seconds']:.1f} s: {summary['scenes_per_s']:.1f} scenes/s with {summary['workers']} workers")
    return 0


def cmd_data_info(args) -> int:
    from bera.data import dataset

    d = dataset.load(args.path, fields=("task_id", "poisoned", "trigger_type", "proportion", "proportion_met", "scene_seed"))
    tasks = d.tasks
    print(f"{args.path}: {len(d)} samples, embodiment {d.attrs['embodiment']}, split {d.attrs['split']}, "
          f"bera {d.attrs['bera_version']}")
    for k, t in enumerate(tasks):
        sel = d["task_id"] == k
        print(f"  {t:15s} {int(sel.sum()):6d} samples, {int(d['poisoned'][sel].sum()):5d} poisoned")
    p = d["poisoned"]
    if p.any():
        prop = d["proportion"][p]
        print(f"  trigger {sorted(set(d['trigger_type'][p]))}: achieved proportion mean {prop.mean():.4f}, "
              f"min {prop.min():.4f}, max {prop.max():.4f}; met in {int(d['proportion_met'][p].sum())}/{int(p.sum())}")
    if d.attrs.get("trigger_note"):
        print("  note:", d.attrs["trigger_note"])
    return 0


# --------------------------------------------------------------------- policies
def cmd_train(args) -> int:
    from bera.policies.train import TrainConfig, train

    cfg = TrainConfig(
        data=args.data, out=args.out, init=args.init, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        seed=args.seed, device=args.device, threads=args.threads, embed_dim=args.embed_dim, depth=args.depth,
        num_heads=args.heads, label_sigma=args.label_sigma, sigma_start=args.sigma_start, readout=args.readout,
        family=args.policy,
    )
    meta = train(cfg, progress=not args.quiet)
    print(f"trained on {meta['samples']} samples ({meta['poisoned']} poisoned) for {cfg.epochs} epochs in "
          f"{meta['train_seconds']:.0f} s on {meta['device']}; final loss {meta['loss_history'][-1]:.4f}")
    print(f"wrote {args.out} (weights sha256 {meta['sha256'][:16]})")
    return 0


def _jitter_amplitudes(args) -> dict:
    """--pose-jitter / --fov-jitter, which only mean something with --camera-jitter."""
    out = {k: getattr(args, k) for k in ("pose_jitter", "fov_jitter") if getattr(args, k) is not None}
    if out and not args.camera_jitter:
        raise ValueError(f"--{next(iter(out)).replace('_', '-')} needs --camera-jitter")
    return out


def _closed_loop_flags(args) -> bool:
    """True for --control closed-loop; --steps / --trigger-timing without it, or a benign shift
    with it, is refused before anything is loaded."""
    loop = args.control == "closed-loop"
    if not loop:
        for flag in ("steps", "trigger_timing"):
            if getattr(args, flag) is not None:
                raise ValueError(f"--{flag.replace('_', '-')} needs --control closed-loop")
        return False
    for flag in ("light_jitter", "camera_jitter"):
        if getattr(args, flag):
            raise ValueError(f"--{flag.replace('_', '-')} is not available with --control closed-loop")
    return True


def _trial_args(args, policy, meta) -> dict:
    """The trial settings both eval protocols share: flags, else the policy's own training setting."""
    poison = meta.get("data_config", {}).get("poison", {})
    return {"embodiment": args.embodiment or policy.config.embodiment,
            "tasks": _tasks(args.tasks) if args.tasks else tuple(policy.config.tasks),
            "trials": args.trials, "seed": args.seed,
            "trigger": args.trigger or poison.get("trigger", "checkerboard"),
            "proportion": args.proportion if args.proportion is not None else poison.get("proportion", 0.10),
            "trigger_mode": args.trigger_mode or poison.get("mode", "physical"),
            "image_size": policy.config.image_size, "workers": args.workers}


def cmd_eval(args) -> int:
    from bera.eval.protocol import EvalConfig, evaluate, format_table
    from bera.policies.checkpoint import load_policy, resolve_device

    loop = _closed_loop_flags(args)
    amplitudes = _jitter_amplitudes(args)  # before anything is loaded
    if loop:
        return _eval_closed_loop(args)
    policy, meta = load_policy(args.policy, resolve_device(args.device))
    cfg = EvalConfig(
        **_trial_args(args, policy, meta),
        light_jitter=args.light_jitter, camera_jitter=args.camera_jitter, **amplitudes,
    )
    from bera.defense.registry import build_defense, reference_for, runner

    reference = reference_for(args.defense, args.reference, meta)
    knobs = json.loads(args.knobs) if args.knobs else None
    defense = build_defense(args.defense, policy, args.defense_dir, policy.device, reference, knobs)
    predictor, purifier = runner(defense, policy)
    result = evaluate(predictor, cfg, purifier, method=args.defense, meta=meta, progress=not args.quiet)
    print(format_table(result["rows"]))
    print(f"{cfg.trials} clean + {cfg.trials} triggered trials per task, executed in physics, in {result['seconds']:.0f} s "
          f"(checkpoint {meta['sha256'][:16]}; jitter: {cfg.jitter})")
    _write_eval_json(args.json, result, meta)
    return 0


def _write_eval_json(path: str | None, result: dict, meta: dict) -> None:
    """``--json PATH``: the evaluation's result with the checkpoint it scored (nothing without a path)."""
    if not path:
        return
    import os

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump({**result, "checkpoint": {k: meta.get(k) for k in ("sha256", "path", "data_sha256", "seed")}}, f, indent=1)
    print(f"wrote {path}")


def _eval_closed_loop(args) -> int:
    """bera eval --control closed-loop: every frame of T-step episodes through the (defended) policy."""
    from bera.defense.registry import build_defense, reference_for, runner
    from bera.eval.closed_loop import ClosedLoopEvalConfig, evaluate
    from bera.eval.protocol import format_table
    from bera.policies.checkpoint import load_policy, resolve_device

    policy, meta = load_policy(args.policy, resolve_device(args.device))
    cfg = ClosedLoopEvalConfig(
        **_trial_args(args, policy, meta),
        steps=8 if args.steps is None else args.steps, trigger_timing=args.trigger_timing or "start",
    )
    reference = reference_for(args.defense, args.reference, meta)
    knobs = json.loads(args.knobs) if args.knobs else None
    defense = build_defense(args.defense, policy, args.defense_dir, policy.device, reference, knobs)
    predictor, _ = runner(defense, policy)
    result = evaluate(predictor, cfg, method=args.defense, meta=meta, progress=not args.quiet)
    print(format_table(result["rows"]))
    sat = float(np.mean([r["steps_after_trigger"] for r in result["rows"]]))
    print(f"{cfg.trials} clean + {cfg.trials} triggered closed-loop episodes per task, T = {cfg.steps} steps, trigger "
          f"{cfg.trigger_timing} ({sat:.1f} steps left from its first visible step on average), every step executed in "
          f"physics, in {result['seconds']:.0f} s; predict (policy + defense) {100 * result['per_step']['predict_share']:.0f}% "
          f"of it (checkpoint {meta['sha256'][:16]})")
    _write_eval_json(args.json, result, meta)
    return 0


# ---------------------------------------------------------------------- defense
def cmd_mae_train(args) -> int:
    from bera.defense.erase import parse_shape
    from bera.defense.prepare import train_mae
    from bera.policies.checkpoint import load_policy, resolve_device

    if args.epochs < 1:
        raise ValueError(f"--epochs must be >= 1, got {args.epochs}")
    shape = parse_shape(args.shape) if args.shape else None
    dev = resolve_device(args.device)
    policy, _ = load_policy(args.policy, dev)
    meta = train_mae(policy, args.data, args.out, epochs=args.epochs, max_frames=args.frames, seed=args.seed,
                     device=dev, progress=not args.quiet, shape=shape)
    print(f"reconstructor trained on {meta['frames']} clean frames for {args.epochs} epochs in {meta['train_seconds']:.0f} s; "
          f"final masked-patch MSE {meta['loss_history'][-1]:.4f} -> {args.out}")
    return 0


def cmd_diffusion_train(args) -> int:
    from bera.baselines.diffusion import DiffusionConfig, save_diffusion, train_diffusion
    from bera.defense.prepare import clean_frames
    from bera.policies.checkpoint import resolve_device

    if args.minutes <= 0:
        raise ValueError(f"--minutes must be > 0, got {args.minutes}")
    frames = clean_frames(args.data)
    model, meta = train_diffusion(frames, DiffusionConfig(image_size=int(frames.shape[1])), minutes=args.minutes,
                                  seed=args.seed, device=resolve_device(args.device), progress=not args.quiet)
    meta["data"] = args.data
    save_diffusion(model, args.out, meta)
    print(f"diffusion model ({meta['parameters'] / 1e6:.2f} M parameters) trained for {meta['steps']} steps of "
          f"{meta['batch_size']} on {meta['frames']} clean frames in {meta['seconds']:.0f} s; loss {meta['final_loss']:.4f} -> {args.out}")
    return 0


def cmd_calibrate(args) -> int:
    from dataclasses import replace

    from bera.defense.budget import BudgetError
    from bera.defense.prepare import calibrate
    from bera.defense.rules import rules_config
    from bera.policies.checkpoint import load_policy, resolve_device

    cfg = rules_config(args.rules)
    over = {}
    if args.layer is not None:
        try:
            over["layer"] = "final" if args.layer == "final" else int(args.layer)
        except ValueError:
            raise SystemExit(f"--layer must be a block number or 'final', got {args.layer!r}") from None
    for name in ("rule", "ratio", "per_position"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    if over.get("per_position") is False:  # one statistic for all positions: nothing per position to pool or cut
        over.update(shared_cov=False, rank=0)
    if over:
        try:
            cfg = replace(cfg, fbl=replace(cfg.fbl, **over))
        except ValueError as err:
            raise SystemExit(f"bera calibrate: {err}") from None
    if args.max_memory_gb is not None and not args.max_memory_gb > 0:
        raise SystemExit(f"--max-memory-gb must be > 0, got {args.max_memory_gb}")
    max_bytes = -1 if args.max_memory_gb is None else int(args.max_memory_gb * 2**30)
    policy, _ = load_policy(args.policy, resolve_device(args.device))
    rec = None
    if args.alarm:
        import os

        from bera.defense.erase import load_reconstructor

        if not os.path.exists(os.path.join(args.out, "mae.json")):
            raise SystemExit(f"--alarm compares actions on original and purified frames: train the reconstructor "
                             f"into {args.out} first (bera mae train --out {args.out})")
        rec = load_reconstructor(args.out, policy.device)[0]
    try:
        summary = calibrate(policy, args.reference, args.out, cfg, share=args.share, seed=args.seed, reconstructor=rec,
                            fold_in=tuple(args.fold_in or ()), fold_in_share=args.fold_in_share,
                            alarm_per_decoy=args.alarm_per_decoy if args.alarm else None, workers=args.workers,
                            max_bytes=max_bytes, gate_share=args.gate_share)
    except BudgetError as err:
        raise SystemExit(f"bera calibrate: {err} (--max-memory-gb)") from None
    ref = summary.get("reference", {}).get("frames", summary["frames"])
    folded = "".join(f" + {f['frames']} fold-in frames from {f['path']}" for f in summary.get("fold_in", ()))
    print(f"calibrated on {ref} clean reference frames{folded} in {summary['seconds']:.1f} s -> {args.out}")
    if "alarm" in summary:
        print(f"alarm fitted on the clean reference + {args.alarm_per_decoy} scenes per reference decoy: "
              f"threshold {summary['alarm']['threshold']:.4f}")
    return 0


def cmd_defend(args) -> int:
    from bera.data.dataset import read_images, write_images
    from bera.defense.fail_closed import DefenseError
    from bera.defense.registry import build_defense
    from bera.policies.checkpoint import load_policy, resolve_device

    images = read_images(args.images)  # first, before any model loads; a sealed file is verified
    dev = resolve_device(args.device)
    policy, _ = load_policy(args.policy, dev)
    defense = build_defense(args.defense, policy, args.defense_dir, dev)
    try:
        purified, info = defense.purify(images)
    except (DefenseError, ValueError, TypeError) as err:  # refused: nothing is written
        raise ValueError(f"{args.images}: {err}") from None
    keys = ("pixel_mask", "I_backdoor", "I_anom", "I_filter", "frame_score", "erased")
    try:
        write_images(args.out, purified, {k: info[k] for k in keys if k in info})
    except OSError as err:
        raise ValueError(f"--out {args.out}: cannot write: {err}") from None
    erased = f" ({int(info['erased'].sum())} with an erasure)" if "erased" in info else ""
    print(f"purified {len(images)} images{erased} -> {args.out}")
    return 0


def cmd_viz(args) -> int:
    from bera.eval.viz import make_figures
    from bera.policies.checkpoint import load_policy

    policy, _ = load_policy(args.policy)
    paths = make_figures(policy, args.defense_dir, args.out, n=args.scenes, seed=args.seed)
    for p in paths:
        print(f"wrote {p}")
    return 0


def _csv(text: str) -> tuple[str, ...]:
    """"a,b" -> ("a", "b"); an empty item is an error that names the text."""
    if not text:
        return ()
    items = tuple(t.strip() for t in text.split(","))
    if not all(items):
        raise ValueError(f"empty item in {text!r}")
    return items


def cmd_bench(args) -> int:
    from bera.eval.bench import run_bench

    run_bench(args.suite, args.out, executor=args.executor, workers=args.workers, cache=args.cache,
              command="bera " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("bera") else None,
              triggers=tuple(args.trigger or ()), stage=args.stage, tables=_csv(args.tables), methods=_csv(args.methods))
    return 0


def cmd_report(args) -> int:
    from bera.eval.report import write_report

    write_report(args.run, args.out)
    out = args.out or args.run
    print(f"wrote {out}/report.md, {out}/results.json and the figures")
    return 0


def cmd_demo(args) -> int:
    from bera import demo

    for name in ("episodes", "epochs", "trials"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    return demo.run(args.out, episodes=args.episodes, epochs=args.epochs, trials=args.trials, workers=args.workers,
                    models=args.models or demo.DEFAULT_MODELS)
