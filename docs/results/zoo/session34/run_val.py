"""Val, physics, every development trigger's policy with today's default folder (G4 + d64e1d1): the probe with
probe_recheck=False (`keep`: a moved rebuild the frame gate rejects is dropped, the frame keeps its own action) at
each (gate, move) setting. A setting is dropped from the later triggers once one policy's clean frames erased pass
2% (issue 10's clean bar: it can no longer be chosen). The riskiest triggers first (session 33's failures).
Writes runs/s34/val/probe_val_T_MOVE_GATES_keep.json.

    python docs/results/zoo/session34/run_val.py                # (the first two triggers, then stopped)
    python docs/results/zoo/session34/run_val.py --after-two    # five more, with the settings still in the running
    python docs/results/zoo/session34/run_val.py --after-seven  # the rest: probe 0.5 at move 1.5 and 1
"""
import json, os, subprocess, sys
ORDER = ["two_tone_soft@0.05", "yellow_sticker", "red_bottle_cap", "toy_cube", "red_dot", "white_square",
         "checkerboard@0.1", "circular_block@0.1", "checkerboard@0.01", "checkerboard@0.02", "checkerboard@0.05",
         "checkerboard@0.2", "circular_block@0.01", "circular_block@0.02", "circular_block@0.05", "circular_block@0.2",
         "brick@0.05", "hex_grid@0.05", "noise_blobs@0.05", "plaid@0.05", "rings@0.05", "star_sticker@0.05", "zigzag@0.05"]
alive = {1.5: [0.5, 0.4, 0.3], 1.0: [0.5, 0.4]}
# the run was restarted after the first two triggers with the settings that can still be chosen: probe 0.3 at move 1.5
# and 0.4 at move 1.0 fell to worst TP 93.3 on the sticker (G4: 93.8, the worst-case TP every setting is judged on)
if len(sys.argv) > 1 and sys.argv[1] == "--after-two":
    ORDER, alive = ORDER[2:], {1.5: [0.5, 0.4], 1.0: [0.5]}
out = "runs/s34/val"
env = {**os.environ, "PROBE_OUT": out}
# restarted again after seven triggers (the machine's time): probe 0.5 at moves 1.5 and 1 in one call per trigger
# (one load, one probe fit); 0.4 at move 1.5 left out, equal to 0.5 at move 1.5 on every one of those seven
if len(sys.argv) > 1 and sys.argv[1] == "--after-seven":
    ORDER = ORDER[7:]
    for t in ORDER:
        subprocess.run([sys.executable, "docs/results/zoo/session33/probe_eval.py", t, "30", "0.5", "1.5,1", "val", "keep"],
                       env=env, check=True)
    sys.exit(0)
for t in ORDER:
    for move, gates in alive.items():
        if not gates:
            continue
        g = ",".join(f"{x:g}" for x in gates)
        subprocess.run([sys.executable, "docs/results/zoo/session33/probe_eval.py", t, "30", g, f"{move:g}", "val", "keep"],
                       env=env, check=True)
        means = json.load(open(f"{out}/probe_val_{t}_{move:g}_{g}_keep.json"))["means"]
        drop = [x for x in gates if means[str(x)]["clean_frames_erased"] > 2.0]
        if drop:
            print(f"{t}: dropped probe {drop} at move {move:g} (clean frames erased over 2%)", flush=True)
        alive[move] = [x for x in gates if x not in drop]
print("settings left:", alive)
