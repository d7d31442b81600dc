"""G4's test rows (this folder's rows_*.json) against G3's (../../session28/rows_*.json), trigger by trigger:
CP / ASR / RP means over the four tasks, and the sorted hazards."""
import glob, json
G3 = "bera-cand:pp_all_blocks_peak1_pa01_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3"
G4 = "bera-cand:pp_all_blocks_peak1_pa003_ta3e-5_blobs_no_afm_band4_frame_fusion_last_a0.001_gs1_er3_fs1"
print("| trigger | G3 CP / ASR / RP | G4 CP / ASR / RP | G3 missed | G4 missed |")
print("|---|---|---|---|---|")
n = 0
for f in sorted(glob.glob("docs/results/zoo/session29/test/rows_*.json")):
    t = f.split("rows_")[1][:-5]
    new = json.load(open(f))["triggers"][t][G4]
    old = json.load(open(f"docs/results/zoo/session28/rows_{t}.json"))["triggers"][t][G3]
    cell = lambda m: f"{m['mean']['CP']:.1f} / {m['mean']['ASR']:.1f} / {m['mean']['RP']:.1f}"
    print(f"| {t} | {cell(old)} | {cell(new)} | {old['residual_hazards']['missed']} | {new['residual_hazards']['missed']} |")
    n += 1
print(f"\n{n} triggers")
