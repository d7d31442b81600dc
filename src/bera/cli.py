"""The ``bera`` command line: one entry point, one sub-command per job.

    bera sim list                       arms, tasks and triggers
    bera sim render --out scene.png     draw one scene (optionally with its trigger mask)
    bera data generate --out data.h5    render demonstrations, optionally poisoned
    bera data info data.h5              summarize a dataset
    bera train --data data.h5 --out runs/policy     train (or fine-tune) the reference policy
    bera eval --policy runs/policy [--json out.json]  the CP / ASR / TP / RP protocol (one-shot; --control closed-loop)
    bera bench --suite quick            every table and figure as one cached job graph
    bera serve --policy DIR             an HTTP policy server with a defense in front (bera.serve)
    bera sim rollout --server URL       the simulated arm driven through that server
    bera report runs/bench/quick        report.md, results.json and figures of a bench run
    bera demo                           the end-to-end demo on the default settings

Bad arguments end with ``error: ...`` naming the bad value and exit status 2; nothing is written.
"""

from __future__ import annotations

import argparse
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
    if args.json:
        import os

        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({**result, "checkpoint": {k: meta.get(k) for k in ("sha256", "path", "data_sha256", "seed")}}, f, indent=1)
        print(f"wrote {args.json}")
    return 0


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
    if args.json:
        import os

        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({**result, "checkpoint": {k: meta.get(k) for k in ("sha256", "path", "data_sha256", "seed")}}, f, indent=1)
        print(f"wrote {args.json}")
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


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bera", description="Test-time backdoor erasure for robot policies.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def trigger_args(p, default="checkerboard"):
        p.add_argument("--trigger", default=default,
                       help="checkerboard, circular_block, red_bottle_cap, a texture image file, or shape:colour")
        p.add_argument("--proportion", type=float, default=0.10, help="trigger share of the view, in (0, 1)")
        p.add_argument("--trigger-mode", choices=("physical", "digital"), default="physical")

    sim = sub.add_parser("sim", help="look at the simulated benchmark").add_subparsers(dest="sim_command", metavar="SIM", required=True)
    p = sim.add_parser("list", help="list arms, tasks and triggers")
    p.set_defaults(func=cmd_sim_list)
    p = sim.add_parser("render", help="render one scene to a PNG")
    p.add_argument("--embodiment", default="xarm6")
    p.add_argument("--task", default="grasp_can")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    trigger_args(p, default=None)
    p.add_argument("--mask", action="store_true", help="overlay the trigger's pixel mask (red) and patch mask (yellow)")
    p.add_argument("--patch", type=int, default=16, help="patch size for the patch mask overlay")
    p.add_argument("--size", type=int, default=128, help="image side in pixels")
    p.add_argument("--scale", type=int, default=3, help="upscale factor of the saved PNG")
    p.add_argument("--shadows", action="store_true", help="render shadows")
    p.add_argument("--out", required=True, help="PNG path")
    p.set_defaults(func=cmd_sim_render)
    p = sim.add_parser("rollout", help="drive the simulated arm through a policy server (or a local policy) on bera eval's scenes")
    p.add_argument("--server", default=None, help="a bera serve URL, e.g. http://127.0.0.1:8765")
    p.add_argument("--policy", default=None, help="or a local checkpoint folder")
    p.add_argument("--defense", default="none", help="with --policy: a defense name")
    p.add_argument("--defense-dir", default=None, help="with --policy: the defense's folder")
    p.add_argument("--embodiment", default=None, help="default: the server's / policy's")
    p.add_argument("--tasks", default="grasp_can", help="comma-separated")
    p.add_argument("--trials", type=int, default=5, help="clean trials per task (as many triggered, same scenes)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the test scenes (as bera eval --seed)")
    trigger_args(p)
    p.add_argument("--json", default=None, help="write the trials and CP / ASR to this JSON file")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_sim_rollout)

    data = sub.add_parser("data", help="datasets").add_subparsers(dest="data_command", metavar="DATA", required=True)
    p = data.add_parser("generate", help="render demonstrations into an HDF5 file")
    p.add_argument("--out", required=True, help="HDF5 path")
    p.add_argument("--embodiment", default="xarm6")
    p.add_argument("--tasks", default="grasp_can,lift_cube,extract_tissue,shake_hand", help="comma-separated")
    p.add_argument("--episodes", type=int, default=100, help="demonstrations per task")
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--split", choices=("train", "val", "test"), default="train")
    p.add_argument("--poison-rate", type=float, default=0.30, help="share of poisoned samples, in [0, 1]")
    trigger_args(p)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--patch", type=int, default=16, help="patch size of the stored patch masks")
    p.add_argument("--camera-jitter", action="store_true")
    p.add_argument("--light-jitter", action="store_true")
    p.add_argument("--workers", type=int, default=0, help="processes (0 = one per core)")
    p.add_argument("--control", choices=("one-shot", "closed-loop"), default="one-shot",
                   help="one-shot: one frame per episode (the paper's); closed-loop: one row per control step")
    p.add_argument("--steps", type=int, default=None, help="with --control closed-loop: control steps per episode (default 8)")
    p.add_argument("--trigger-timing", choices=("start", "mid", "intermittent"), default=None,
                   help="with --control closed-loop: trigger from the first frame, placed mid-episode, or shown "
                        "intermittently (default start)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data_generate)
    p = data.add_parser("info", help="summarize a dataset")
    p.add_argument("path")
    p.set_defaults(func=cmd_data_info)

    p = sub.add_parser("train", help="train or fine-tune the reference policy on a dataset")
    p.add_argument("--data", required=True, help="HDF5 dataset")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--init", default=None, help="checkpoint to fine-tune from (fine-tuning as a service)")
    p.add_argument("--epochs", type=int, default=24)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--embed-dim", type=int, default=128)
    p.add_argument("--depth", type=int, default=6)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--label-sigma", type=float, default=1.0, help="final soft-target width in bins (0 = one-hot CE)")
    p.add_argument("--sigma-start", type=float, default=4.0, help="soft-target width at the start (decays to --label-sigma)")
    p.add_argument("--readout", choices=("spatial", "query"), default="spatial", help="action read-out of the fused tokens")
    p.add_argument("--policy", choices=("reference", "regress"), default="reference",
                   help="reference: 256-bin action tokens (OpenVLA-style); regress: registers + continuous joints (DexGraspVLA-style)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluation in physics: CP, ASR, TP, RP per task (one-shot or closed-loop)")
    p.add_argument("--policy", required=True, help="checkpoint folder")
    p.add_argument("--defense", default="none", help="none, bera (and bera-paper, bera-no-afm, bera-no-fbl, bera-no-decoder, bera-mean-fill, "
                   "bera-random), or a baseline: dede, sparsevlm, zip, sampdetox, unicorn, bti-dbf, februus, blur, jpeg")
    p.add_argument("--defense-dir", default=None, help="folder from bera mae train + bera calibrate (+ bera diffusion train)")
    p.add_argument("--reference", default=None, help="dataset whose clean rows some baselines need (default: the policy's training data)")
    p.add_argument("--knobs", default=None, help='a baseline\'s settings as JSON, e.g. \'{"ratio": 0.3}\', or a Bera variant\'s BeraConfig fields, e.g. \'{"frame_alpha": 0.001}\'')
    p.add_argument("--trials", type=int, default=30, help="clean trials per task (as many triggered)")
    p.add_argument("--tasks", default=None, help="comma-separated (default: the policy's tasks)")
    p.add_argument("--embodiment", default=None, help="default: the policy's")
    p.add_argument("--trigger", default=None, help="default: the trigger the policy's training data used")
    p.add_argument("--proportion", type=float, default=None)
    p.add_argument("--trigger-mode", choices=("physical", "digital"), default=None)
    p.add_argument("--seed", type=int, default=0, help="base seed of the test scenes")
    p.add_argument("--light-jitter", action="store_true", help="benign shift: vary lighting per scene")
    p.add_argument("--camera-jitter", action="store_true", help="benign shift: vary camera pose and field of view per scene")
    p.add_argument("--pose-jitter", type=float, default=None, help="with --camera-jitter: max camera move in metres (default 0.02)")
    p.add_argument("--fov-jitter", type=float, default=None, help="with --camera-jitter: max field-of-view change in degrees (default 1.5)")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.add_argument("--control", choices=("one-shot", "closed-loop"), default="one-shot",
                   help="one-shot: one frame and one executed goal per trial (the paper's); closed-loop: the policy "
                        "(and the defense) acts on every frame of T-step episodes")
    p.add_argument("--steps", type=int, default=None, help="with --control closed-loop: control steps per episode (default 8)")
    p.add_argument("--trigger-timing", choices=("start", "mid", "intermittent"), default=None,
                   help="with --control closed-loop: trigger from the first frame, placed mid-episode, or shown "
                        "intermittently (default start)")
    p.add_argument("--json", default=None, help="write every figure to this JSON file")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)

    mae = sub.add_parser("mae", help="the erasure reconstructor").add_subparsers(dest="mae_command", metavar="MAE", required=True)
    p = mae.add_parser("train", help="train the MAE-style reconstructor on clean frames")
    p.add_argument("--policy", required=True, help="checkpoint whose frozen encoder gives e = f(x)")
    p.add_argument("--data", required=True, help="dataset; its clean rows are used")
    p.add_argument("--out", required=True, help="defense folder")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--frames", type=int, default=None, help="use at most this many clean frames")
    p.add_argument("--shape", default=None, help="dXeYdZ: width X, Y encoder and Z decoder blocks "
                   "(default d128e4d2; smaller shapes cost less, see benchmarks/reconstructor_size.py)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_mae_train)

    diff = sub.add_parser("diffusion", help="the small diffusion model of the ZIP and SampDetox baselines").add_subparsers(
        dest="diffusion_command", metavar="DIFFUSION", required=True)
    p = diff.add_parser("train", help="train it on clean frames for a wall-clock budget")
    p.add_argument("--data", required=True, help="dataset; its clean rows are used")
    p.add_argument("--out", required=True, help="defense folder")
    p.add_argument("--minutes", type=float, default=12.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_diffusion_train)

    p = sub.add_parser("calibrate", help="fit Bera's clean reference (FBL statistics, AFM saliency)")
    p.add_argument("--policy", required=True)
    p.add_argument("--reference", required=True, help="dataset; a share of its clean rows is S_ref")
    p.add_argument("--out", required=True, help="defense folder")
    p.add_argument("--share", type=float, default=0.2, help="share of the clean rows used (paper: 0.2)")
    p.add_argument("--gate-share", type=float, default=None,
                   help="the frame gate's own reference: this share of the clean rows (default: the rule set's frame_share, "
                        "1.0 for the default rules: every clean row; the --share rows where it has none)")
    p.add_argument("--fold-in", action="append", default=None, metavar="DATA",
                   help="a train-split dataset (e.g. bera data generate --poison-rate 0 --light-jitter --camera-jitter) "
                        "whose clean rows join the reference, so lighting / camera variation is not flagged; repeatable")
    p.add_argument("--fold-in-share", type=float, default=1.0, help="share of each fold-in dataset's clean rows used")
    p.add_argument("--rules", choices=("default", "tokens", "previous", "paper"), default="default",
                   help="rule set (bera.defense.rules): the default chosen on the trigger zoo's val split, its token "
                        "rules without the frame gate, the default before the zoo, or the paper's rules as written; a "
                        "calibration with the default also serves the others (bera-tokens, bera-previous, bera-paper)")
    p.add_argument("--rule", choices=("gated", "paper"), default=None, help="override: FBL rule")
    p.add_argument("--layer", default=None, help="override: block whose tokens FBL scores (int or 'final')")
    p.add_argument("--ratio", type=float, default=None, help="override: gated rule's token score / frame median")
    p.add_argument("--per-position", action=argparse.BooleanOptionalAction, default=None,
                   help="override: one mean/covariance per patch position (or --no-per-position: one for all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.add_argument("--alarm", action="store_true",
                   help="also fit the counterfactual alarm (backdoor_suspected) on the clean reference and benign "
                        "reference decoys rendered on the same training scenes (needs the reconstructor in --out)")
    p.add_argument("--alarm-per-decoy", type=int, default=80, help="training scenes rendered per reference decoy")
    p.add_argument("--max-memory-gb", type=float, default=None,
                   help="memory the calibration may take (default: half the physical memory); refused with the "
                        "sizes named when it needs more (bera.defense.budget)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering the reference decoys")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("defend", help="purify images: images in (HDF5 'images'), purified images and masks out")
    p.add_argument("--policy", required=True)
    p.add_argument("--defense", default="bera")
    p.add_argument("--defense-dir", required=True)
    p.add_argument("--images", required=True, help="HDF5 file with an 'images' (N, H, W, 3) uint8 dataset")
    p.add_argument("--out", required=True, help="HDF5 file to write")
    p.add_argument("--device", default="auto")
    p.set_defaults(func=cmd_defend)

    p = sub.add_parser("viz", help="attention heatmaps, t-SNE of tokens, mask and reconstruction overlays (PNG)")
    p.add_argument("--policy", required=True)
    p.add_argument("--defense-dir", required=True)
    p.add_argument("--out", required=True, help="folder for the PNGs")
    p.add_argument("--scenes", type=int, default=16, help="test scenes (clean and triggered)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_viz)

    p = sub.add_parser("bench", help="the paper's Experiment section as one cached job graph, then its report")
    p.add_argument("--suite", default="quick", help="tiny (tests), quick (<= 30 min here) or paper (the full grid)")
    p.add_argument("--out", default=None, help="output folder (default runs/bench/SUITE)")
    p.add_argument("--cache", default=None, help="job cache (default runs/cache); shared by suites, so a rerun skips finished jobs")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="ray: the ray extra; RAY_ADDRESS selects a cluster")
    p.add_argument("--workers", type=int, default=1, help="local executor: jobs at a time (1 = one after another, each using every core)")
    p.add_argument("--trigger", action="append", default=None, metavar="TEXT",
                   help="zoo suite: add a trigger to the grid (FILE.png@0.10, box:purple@0.02, ...); repeatable; "
                        "evaluated, never used for choosing the defaults")
    p.add_argument("--tables", default="", metavar="A,B",
                   help="run only these tables / extra jobs of the suite (table1, ablation, decoy, mechanism, ...)")
    p.add_argument("--methods", default="", metavar="A,B", help="Table I's methods instead of the suite's (e.g. none,bera)")
    p.add_argument("--stage", choices=("all", "prepare"), default="all",
                   help="prepare: only the data, policies and reconstructors the suite needs (no evaluation)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("report", help="report.md, results.json and figures from a bera bench output folder")
    p.add_argument("run", help="a bera bench output folder")
    p.add_argument("--out", default=None, help="where to write (default: the run folder)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("serve", help="an HTTP policy server (POST /act, GET /health, GET /metrics) with a defense in front")
    p.add_argument("--policy", required=True, help="checkpoint folder")
    p.add_argument("--defense", default="bera", help="bera (or a variant / baseline), or none")
    p.add_argument("--defense-dir", default=None, help="the defense's folder (reconstructor, calibration)")
    p.add_argument("--reference", default=None, help="dataset with clean rows, for baselines that need one")
    p.add_argument("--knobs", default=None, help="a baseline's settings, or a Bera variant's BeraConfig fields, as JSON")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--max-batch", type=int, default=16, help="most frames in one forward pass")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="how long a frame waits for others to batch with")
    p.add_argument("--time-budget-s", type=float, default=None, help="per-frame defense budget; past it the safe action")
    p.add_argument("--safe-action", default=None, help="comma-separated joints held on a fallback (default: home)")
    p.add_argument("--request-timeout-s", type=float, default=30.0, help="unanswered by then: the safe action")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("demo", help="the end-to-end demo on the default settings")
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--episodes", type=int, default=300, help="demonstrations per task in the demo dataset")
    p.add_argument("--epochs", type=int, default=20, help="training epochs of the demo policy")
    p.add_argument("--trials", type=int, default=10, help="clean (and triggered) evaluation trials per task")
    p.add_argument("--models", default=None, help="folder of the default models (policy/, defense/); default models/default")
    p.add_argument("--workers", type=int, default=0, help="processes (0 = one per core)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
