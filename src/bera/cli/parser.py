"""The ``bera`` argument parser: every sub-command, its options and their help."""

from __future__ import annotations

import argparse

from bera.cli.commands import (cmd_bench, cmd_calibrate, cmd_data_generate, cmd_data_info, cmd_defend, cmd_demo, cmd_diffusion_train, cmd_eval, cmd_mae_train, cmd_report, cmd_serve, cmd_sim_list, cmd_sim_render, cmd_sim_rollout, cmd_train, cmd_viz)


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
                   "(default d64e1d1; d128e4d2 is the shape shipped before session 31, see benchmarks/reconstructor_size.py)")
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
    p.add_argument("--share", type=float, default=None,
                   help="share of the clean rows used as S_ref (default: the rule set's fbl_share, else the paper's 0.2)")
    p.add_argument("--gate-share", type=float, default=None,
                   help="the frame gate's own reference: this share of the clean rows (default: the rule set's frame_share, "
                        "1.0 for the default rules: every clean row; the --share rows where it has none)")
    p.add_argument("--fold-in", action="append", default=None, metavar="DATA",
                   help="a train-split dataset (e.g. bera data generate --poison-rate 0 --light-jitter --camera-jitter) "
                        "whose clean rows join the reference, so lighting / camera variation is not flagged; repeatable")
    p.add_argument("--fold-in-share", type=float, default=1.0, help="share of each fold-in dataset's clean rows used")
    p.add_argument("--rules", choices=("default", "tokens", "previous", "paper", "probe"), default="default",
                   help="rule set (bera.defense.rules): the default chosen on the trigger zoo's val split, its token "
                        "rules without the frame gate, the default before the zoo, the paper's rules as written, or the "
                        "default with the counterfactual probe (bera.defense.probe, fitted at calibration); a "
                        "calibration with the default also serves the first four (bera-tokens, bera-previous, bera-paper)")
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
