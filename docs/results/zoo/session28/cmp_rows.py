import json, glob
diff = n = 0
for f in sorted(glob.glob("docs/results/zoo/session28/rows_*.json")):
    t = f.split("rows_")[1][:-5]
    a = json.load(open(f))["triggers"][t]
    b = json.load(open(f"docs/results/zoo/session27/residual_{t}.json"))["triggers"][t]
    for m in a:
        key = lambda r: (r["CP"], r["ASR"], r["RP"], r.get("clean_frames_erased"), r.get("clean_frames_gated"), r.get("triggered_frames_erased"))
        for ra, rb in zip(a[m]["rows"], b[m]["rows"]):
            n += 1
            if key(ra) != key(rb):
                diff += 1; print("DIFF", t, m[:10], ra["task"], key(ra), key(rb))
        if a[m].get("residual_hazards") != b[m].get("residual_hazards"):
            print("residual differs", t, a[m].get("residual_hazards"), b[m].get("residual_hazards"))
print(len(glob.glob("docs/results/zoo/session28/rows_*.json")), "triggers,", n, "task rows compared,", diff, "differ")
