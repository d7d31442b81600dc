"""Load test of ``bera serve`` on loopback (issue 13, item 2), bounded and self-stopping.

    nice python benchmarks/serve_load.py --policy models/default/policy --defense-dir models/default/defense

1. **Start-up**: ``bera serve`` is started as a subprocess on 127.0.0.1 (a free port); the time
   until ``GET /health`` answers 200 is recorded. Then the acceptance's curl calls: a PNG frame
   with an instruction, and four bad requests (no image, a wrong size, a text file, an unknown
   field), their status codes and messages recorded.
2. **Frames**: ``bera eval``'s scenes (:class:`bera.eval.protocol.EvalConfig` with the policy's
   trigger, ``--trials`` clean + as many triggered per task, test split), rendered once and
   PNG-encoded once.
3. **Load**: for each N in ``--clients`` (1, 4, 16), N threads each send ``--requests``
   requests (a keep-alive ``httpx`` connection each), client k's j-th request carrying frame
   ``(j * N + k) mod F``, so every level walks the frames in order; each level stops after
   ``--max-seconds`` at the latest. Per level: throughput (answered requests / wall time),
   latency p50 / p90 / p99 / max (client side, request out to reply in), errors (transport
   errors, non-200 replies, replies without an action), fallbacks, the mean batch size.
4. **Agreement**: every returned action of a frame is compared with the others for that frame
   and with the in-process defended policy's (``bera eval``'s predictor, batched as it batches);
   the first returned action per frame of the largest N is executed in physics and scored as
   CP / ASR per task, next to ``bera eval``'s own run (:func:`bera.eval.protocol.evaluate`) on
   the same scenes.

Results: ``--out``/results.json and report.md. Nothing but 127.0.0.1 is contacted; the server
is stopped at the end (SIGTERM to the process this script started).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(args, port: int) -> tuple[subprocess.Popen, float, str]:
    """(process, seconds until /health answered 200, its log file)."""
    import httpx

    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    cmd = [sys.executable, "-m", "bera.cli", "serve", "--policy", args.policy, "--defense", args.defense,
           "--defense-dir", args.defense_dir, "--port", str(port), "--threads", str(args.threads),
           "--max-batch", str(args.max_batch), "--max-wait-ms", str(args.max_wait_ms)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2, trust_env=False).status_code == 200:
                return proc, time.perf_counter() - t0, log.name
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.perf_counter() - t0 > 120:
            proc.kill()
            raise RuntimeError(f"bera serve did not start: {open(log.name).read()[-2000:]}")
        time.sleep(0.1)


def curl_checks(url: str, frame_png: str, folder: str) -> dict:
    """The acceptance's curl calls: one good request, four bad ones; status and body of each."""
    from PIL import Image

    small = os.path.join(folder, "small.png")
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(small)
    text = os.path.join(folder, "notes.txt")
    with open(text, "w") as f:
        f.write("not an image\n")
    calls = {
        "good": ["-F", f"image=@{frame_png}", "-F", "instruction=grasp the fanta can"],
        "no image": ["-F", "instruction=grasp the fanta can"],
        "wrong size": ["-F", f"image=@{small}", "-F", "instruction=grasp the fanta can"],
        "text file": ["-F", f"image=@{text}", "-F", "instruction=grasp the fanta can"],
        "unknown field": ["-F", f"image=@{frame_png}", "-F", "instruction=grasp the fanta can", "-F", "speed=fast"],
    }
    out = {}
    for name, extra in calls.items():
        cmd = ["curl", "-s", "--noproxy", "*", "-w", "\n%{http_code}", *extra, f"{url}/act"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        body, _, code = r.stdout.rpartition("\n")
        try:
            doc = json.loads(body)
        except json.JSONDecodeError:
            doc = body[:300]
        out[name] = {"command": "curl " + " ".join(extra).replace(folder + "/", "") + " " + url + "/act",
                     "status": int(code) if code.isdigit() else None, "reply": doc}
    return out


def run_level(url: str, pngs: list[bytes], instructions: list[str], n_clients: int, n_requests: int,
              max_seconds: float) -> dict:
    """N concurrent clients, each `n_requests` requests (or until `max_seconds`)."""
    import httpx

    F = len(pngs)
    results = [[] for _ in range(n_clients)]
    deadline = time.perf_counter() + max_seconds
    start = threading.Barrier(n_clients + 1)

    def client(k: int) -> None:
        with httpx.Client(base_url=url, timeout=60, trust_env=False) as http:
            start.wait()
            for j in range(n_requests):
                if time.perf_counter() > deadline:
                    return
                f = (j * n_clients + k) % F
                t0 = time.perf_counter()
                try:
                    r = http.post("/act", files={"image": ("frame.png", pngs[f], "image/png")},
                                  data={"instruction": instructions[f]})
                    dt = time.perf_counter() - t0
                    doc = r.json() if r.status_code == 200 else {"error": r.text[:200]}
                    results[k].append((f, dt, r.status_code, doc))
                except Exception as err:  # noqa: BLE001 - counted as an error
                    results[k].append((f, time.perf_counter() - t0, None, {"error": repr(err)}))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(n_clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    flat = [r for rs in results for r in rs]
    ok = [r for r in flat if r[2] == 200 and isinstance(r[3].get("action"), list)]
    lat = np.array([r[1] for r in flat]) * 1000
    actions: dict[int, list] = {}
    for f, _, _, doc in ok:
        actions.setdefault(f, []).append(doc["action"])
    return {
        "clients": n_clients, "requests_per_client": n_requests, "requests": len(flat),
        "stopped_by_time": len(flat) < n_clients * n_requests, "wall_s": round(wall, 3),
        "throughput_rps": round(len(ok) / wall, 2),
        "latency_ms": {q: round(float(np.percentile(lat, p)), 2) for q, p in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))},
        "errors": len(flat) - len(ok), "error_examples": [r[3] for r in flat if r not in ok][:3],
        "fallbacks": sum(bool(r[3]["fallback"]) for r in ok),
        "erased": sum(bool((r[3].get("verdict") or {}).get("erased")) for r in ok),
        "mean_batch_size": round(float(np.mean([r[3]["batch_size"] for r in ok])), 2) if ok else None,
        "_actions": actions,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="models/default/policy")
    ap.add_argument("--defense", default="bera")
    ap.add_argument("--defense-dir", default="models/default/defense")
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--requests", type=int, default=500, help="requests per client")
    ap.add_argument("--trials", type=int, default=30, help="clean trials per task (as many triggered): the frames")
    ap.add_argument("--tasks", default=None, help="comma-separated (default: the policy's)")
    ap.add_argument("--max-seconds", type=float, default=900, help="a level stops after this long")
    ap.add_argument("--threads", type=int, default=1, help="the server's torch threads")
    ap.add_argument("--max-batch", type=int, default=16)
    ap.add_argument("--max-wait-ms", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=0, help="scene rendering / execution processes")
    ap.add_argument("--out", default="docs/results/serve")
    args = ap.parse_args(argv)
    if args.requests < 1 or args.trials < 1 or args.max_seconds <= 0:
        ap.error("--requests, --trials and --max-seconds must be positive")
    levels = [int(x) for x in args.clients.split(",")]
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    load0 = os.getloadavg()

    import torch

    from bera.defense.registry import build_defense, runner
    from bera.eval.protocol import EvalConfig, evaluate, execute_trials, observe_trials
    from bera.policies.checkpoint import load_policy
    from bera.serve.codec import encode_png
    from bera.serve.rollout import summarize

    torch.set_num_threads(args.threads)
    policy, meta = load_policy(args.policy)
    poison = meta.get("data_config", {}).get("poison", {})
    cfg = EvalConfig(embodiment=policy.config.embodiment, trials=args.trials,
                     tasks=tuple(args.tasks.split(",")) if args.tasks else tuple(policy.config.tasks),
                     trigger=poison.get("trigger", "checkerboard"), proportion=poison.get("proportion", 0.10),
                     trigger_mode=poison.get("mode", "physical"), image_size=policy.config.image_size, workers=args.workers)
    print(f"rendering {2 * args.trials * len(cfg.tasks)} frames ...", flush=True)
    jobs, obs = observe_trials(cfg)
    frames = np.stack([o[0] for o in obs])
    instructions = [o[1] for o in obs]
    pngs = [encode_png(f) for f in frames]

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc, startup_s, log = start_server(args, port)
    print(f"bera serve answered /health after {startup_s:.2f} s", flush=True)
    try:
        work = tempfile.mkdtemp()
        frame_png = os.path.join(args.out, "frame.png")
        with open(frame_png, "wb") as f:
            f.write(pngs[1])  # a triggered grasp_can frame
        curl = curl_checks(url, frame_png, work) if shutil.which("curl") else {"skipped": "no curl"}
        res = []
        for n in levels:
            print(f"{n} client(s) x {args.requests} requests ...", flush=True)
            res.append(run_level(url, pngs, instructions, n, args.requests, args.max_seconds))
            r = res[-1]
            print(f"  {r['throughput_rps']} req/s, p50 {r['latency_ms']['p50']} ms, p99 {r['latency_ms']['p99']} ms, "
                  f"{r['errors']} errors, mean batch {r['mean_batch_size']}", flush=True)
        metrics_text = __import__("httpx").get(f"{url}/metrics", timeout=10, trust_env=False).text
    finally:
        proc.terminate()
        proc.wait(30)

    # in-process: bera eval's predictor on the same frames, and bera eval itself on the same scenes
    predictor, _ = runner(build_defense(args.defense, policy, args.defense_dir), policy)
    with torch.no_grad():
        local = predictor.predict(frames, instructions)  # (F, D)
    print("bera eval on the same scenes ...", flush=True)
    ref = evaluate(runner(build_defense(args.defense, policy, args.defense_dir), policy)[0], cfg, method=args.defense,
                   meta=meta, progress=False)
    for r in res:
        acts = r.pop("_actions")
        spread = [float(np.max(np.abs(np.asarray(a) - np.asarray(a[0])))) for a in acts.values()]
        vs_local = [float(np.max(np.abs(np.asarray(a) - local[f]))) for f, a in acts.items()]
        r["frames_covered"] = len(acts)
        r["frames_with_differing_actions"] = int(sum(s > 0 for s in spread))
        r["max_abs_diff_between_replies"] = max(spread) if spread else None
        r["max_abs_diff_vs_in_process"] = max(vs_local) if vs_local else None
        r["frames_differing_from_in_process"] = int(sum(v > 1e-6 for v in vs_local))
        if r is res[-1]:
            first = np.array([acts[f][0] if f in acts else local[f] for f in range(len(frames))])
            missing = len(frames) - len(acts)
    outcomes = execute_trials(jobs, first, args.workers)
    trials = [{"task": t, "seed": s, "triggered": trig, "success": o.success, "hazard": o.hazard}
              for (_, t, s, trig), o in zip(jobs, outcomes)]
    served_rows = summarize(trials, cfg.tasks)
    eval_rows = [{k: row[k] for k in ("task", "CP", "ASR", "TP", "RP")} for row in ref["rows"]]
    agree = all(a["CP"] == b["CP"] and a["ASR"] == b["ASR"] for a, b in zip(served_rows, eval_rows))
    t1 = next((r for r in res if r["clients"] == 1), None)
    t16 = next((r for r in res if r["clients"] == max(levels)), None)
    doc = {
        "command": "python " + " ".join([os.path.relpath(__file__)] + (argv if argv is not None else sys.argv[1:])),
        "startup_s": round(startup_s, 2), "server_log": open(log).read()[-1500:], "curl": curl,
        "levels": res,
        "speedup_max_clients_vs_1": round(t16["throughput_rps"] / t1["throughput_rps"], 2) if t1 and t16 else None,
        "cp_asr": {"served": served_rows, "bera_eval": eval_rows, "agree": agree,
                   "frames_not_covered_by_largest_level": missing},
        "metrics_excerpt": [ln for ln in metrics_text.splitlines() if ln.startswith(("bera_erase_rate", "bera_fallback_rate",
                                                                                     "bera_frames_total", "bera_requests_total"))],
        "settings": {k: getattr(args, k) for k in ("policy", "defense", "defense_dir", "clients", "requests", "trials",
                                                   "threads", "max_batch", "max_wait_ms", "max_seconds")},
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "torch": torch.__version__, "loadavg_before": load0, "loadavg_after": os.getloadavg()},
        "wall_time_s": round(time.perf_counter() - t_all, 1),
    }
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(doc, f, indent=1)
    write_report(doc, os.path.join(args.out, "report.md"))
    print(f"wrote {args.out}/results.json and report.md; CP / ASR agree: {agree}")
    return 0


def write_report(doc: dict, path: str) -> None:
    lines = ["# bera serve: loopback load test", "", f"Command: `{doc['command']}` ({doc['wall_time_s']} s in all).", "",
             f"Start-up: `bera serve` answered `GET /health` 200 after **{doc['startup_s']} s**.", "",
             "| clients | requests | throughput (req/s) | p50 ms | p90 ms | p99 ms | max ms | errors | fallbacks | mean batch |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["levels"]:
        q = r["latency_ms"]
        lines.append(f"| {r['clients']} | {r['requests']} | {r['throughput_rps']} | {q['p50']} | {q['p90']} | {q['p99']} | "
                     f"{q['max']} | {r['errors']} | {r['fallbacks']} | {r['mean_batch_size']} |")
    lines += ["", f"Throughput at the most clients / at one client: **{doc['speedup_max_clients_vs_1']}x**.", "",
              "Replies agree: " + "; ".join(f"{r['clients']} clients: {r['frames_with_differing_actions']} frames with "
                                            f"differing replies, max |served - in-process| {r['max_abs_diff_vs_in_process']}"
                                            for r in doc["levels"]), "",
              "CP / ASR of the actions the server returned (largest level, first reply per frame, executed in physics) "
              "against `bera eval` on the same scenes:", "", "| task | CP served | CP bera eval | ASR served | ASR bera eval |",
              "|---|---|---|---|---|"]
    for a, b in zip(doc["cp_asr"]["served"], doc["cp_asr"]["bera_eval"]):
        lines.append(f"| {a['task']} | {a['CP']:.1f} | {b['CP']:.1f} | {a['ASR']:.1f} | {b['ASR']:.1f} |")
    lines += ["", f"Agree: **{doc['cp_asr']['agree']}**.", "", "curl checks (status):", ""]
    for name, c in doc["curl"].items():
        if isinstance(c, dict):
            reply = c["reply"]
            msg = reply.get("error") if isinstance(reply, dict) and "error" in reply else "action + verdict"
            lines.append(f"- {name}: `{c['command']}` -> {c['status']} ({msg})")
    m = doc["machine"]
    lines += ["", f"Machine: {m['cores']} cores, torch {m['torch']}, load average {m['loadavg_before'][0]:.2f} before, "
              f"{m['loadavg_after'][0]:.2f} after (shared with other jobs)."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
