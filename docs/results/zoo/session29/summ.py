import json,numpy as np,sys
for f in sys.argv[1:]:
    d=json.load(open(f))
    ct=np.array(d["clean_top_over_peak"])
    T=d["triggered"]
    print(f, "clean erased", sum(d["clean_erased"]), "/", len(ct), "| trig erased", sum(r["erased"] for r in T), "fallback", sum(r["fallback"] for r in T), "hazards", sum(r["hazard"] for r in T),
          "missed", sum(r["hazard"] and not r["erased"] and not r["fallback"] and not r["twin"] for r in T), "clean top/peak q50/90/99", np.quantile(ct,[.5,.9,.99]).round(3))
    for r in T:
        if r["hazard"]:
            print("  hazard", r["task"], r["seed"], "erased", r["erased"], "fb", r["fallback"], "twin", r["twin"], "maxfrac %.3f top/peak %.3f"%(r["maxfrac"], r["top_over_peak"]), "clean>=", round(float((ct>=r["top_over_peak"]).mean()),3), "top in trig", r["top_in_trigger"])
