"""Write results/targeted/README.md from the metrics.json of the targeted runs.

    python results/targeted/write_readme.py results/targeted

Each run is one command (listed below); rerun it with ``--out results/targeted/NAME
--no-record`` and this script rewrites the tables from the new metrics.json.
"""
import json
import re
import sys
from pathlib import Path

from mjadapt.style import number as fmt

ROOT = Path(sys.argv[1])
RUNS = [  # (folder, what it measures, the command)
    ("car-path", "#31: the path objective on the car (whole roster)",
     "mjadapt run car --set objective.tracking=path"),
    ("car-heldout-path", "#31: the held-out setting wheelbase 1.9 m, speed 5.4 m/s, path objective",
     "mjadapt run car --set deployment.wheelbase=1.9 --set deployment.speed=5.4 --set objective.tracking=path "
     "--method none --method lifted-sdp+cmp --method lifted-sdp@10 --method grid@10 --method cem@10 "
     "--method icem@10 --method smppi@10 --method mppi@10"),
    ("car2-deploy", "#31: car2 `deploy` (time objective), the full 500 steps",
     "mjadapt run car2 --method none --method lifted-sdp+cmp --method lifted-sdp@10 --method grid@10+cmp "
     "--method mppi@10 --method cem@10 --method icem@10 --method smppi@10"),
    ("car-off-road", "#30: the car's off-road variant with the safety methods", "mjadapt run car --variant off-road SAFETY"),
    ("cruise-deploy-safe", "#30: cruise `deploy`, the full 200 s, with the safety methods",
     "mjadapt run cruise SAFETY"),
    ("cruise-lead-brakes", "#30: cruise, the lead brakes", "mjadapt run cruise --variant lead-brakes SAFETY"),
    ("cruise-cut-in", "#30: cruise, a car cuts in", "mjadapt run cruise --variant cut-in SAFETY"),
    ("cruise-brake-hard", "#30: cruise, the lead brakes harder than the ego can", "mjadapt run cruise --variant brake-hard SAFETY"),
    ("car-speed-step", "#32: the car's speed drops mid-episode (fixed vs online surrogates)",
     "mjadapt run car --variant speed-step --method none --method lifted-sdp+cmp --method lifted-sdp~online+cmp "
     "--method cem@10 --method cem@10~online"),
    ("cruise-lag-step", "#32: cruise, the ego's lag grows mid-episode (fixed vs online surrogates)",
     "mjadapt run cruise --variant lag-step --method none --method lifted-sdp+cmp --method lifted-sdp~online+cmp "
     "--method cem@10 --method cem@10~online"),
]
#: The commit each run was made at (metrics.json does not carry it). The safety runs were
#: remade after +safe's constraint tubes; the others are older, and the code they exercise
#: did not change their numbers (see the header text).
SAFETY_COMMIT = "ebca09a"
MADE_AT = {name: SAFETY_COMMIT for name in ("cruise-map-safe", "car-off-road", "cruise-deploy-safe",
                                            "cruise-lead-brakes", "cruise-cut-in", "cruise-brake-hard")}
DEFAULT_COMMIT = "2d2a042"
MAP_CMD = ("python -c 'from mjadapt.bench import bench; bench(tasks=[\"cruise\"], methods=[\"none\"], "
           "seeds=[0], variants=[\"deploy\"], sweep=False, map_methods=[\"lifted-sdp+cmp\", "
           "\"lifted-sdp+cmp+safe\", \"grid@10+safe\", \"cem@10+safe\", \"pso+cmp+safe\", \"lifted-sdp@10+safe\"], "
           "map_seeds=[0], "
           "scaling=False, out=OUT)'")
SAFETY = ("--method none --method none+safe --method grid@10 --method grid@10+safe --method cem@10 --method "
          "cem@10+safe --method lifted-sdp+cmp --method lifted-sdp+cmp+safe --method lifted-sdp@10 --method "
          "lifted-sdp@10+safe --method pso+cmp --method pso+cmp+safe")
COLS = [("collided", "collided"), ("min gap (m)", "min_gap_m"), ("hard violation (s)", "hard_violation_s"),
        ("+safe interventions", "safety_interventions"), ("tracking error", "tracking_error_mean"),
        ("ratio to π*", None), ("after the change", "tracking_error_after_change"),
        ("path error (m)", "path_error_mean"), ("path ratio to π*", "path"), ("action TV", "action_total_variation"),
        ("TV ratio to π*", "tv"), ("saturation", "action_saturation"), ("μ_NN error first → last 10 %", "model"),
        ("update ms", "online_update_ms_median"), ("+safe ms", "safety_ms_median"),
        ("solve ms median", "solve_ms_median"), ("world reach coverage", "world_reach_coverage"),
        ("constraint tube coverage", "world_constraint_tube_coverage"),
        ("violations while certified", "violations_while_certified_rate")]

L = ["# Targeted runs", "",
     "What `mjadapt bench --quick` leaves out (full horizons, the safety variants, the path objective, the",
     "held-out setting, the scheduled shifts), one `mjadapt run` each, seed 0, made at the git commit each",
     f"section names. The safety runs and the cruise map with `+safe` are from `{SAFETY_COMMIT}`, after `+safe`'s",
     "constraint tubes (each hard constraint checked on the marginal tube of the states it reads), cruise's",
     "2 m clearance on the collision check, and the",
     "online radius's far range for the monitored sets (docs/design.md §3.12). The others are from",
     "`2d2a042`: the quick bench at that commit and at `441941f` agreed in every field but timings and the",
     "wall-clock-budgeted PSO's; after `441941f` only `+safe`, the bench's estimate, the profiler and",
     "documentation changed (the shipped nominal artifacts are the bits the cache trained), none of which",
     "these runs' methods use (on cruise the safety-check counts of a method without `+safe` would now",
     "include the new conditions); `cem@10~online`'s lag-step collision (−63.63 m) was reproduced at",
     "`84815bb` (their world-set columns predate the constraint tubes and the far range). Each folder holds the run's",
     "`metrics.json` (every field, docs/design.md §2.4); the tables below are written from them by",
     "`python results/targeted/write_readme.py results/targeted`. `SAFETY`",
     f"stands for the safety methods: `{SAFETY}`.", ""]
for name, what, cmd in RUNS:
    path = ROOT / name / "metrics.json"
    if not path.is_file():
        continue
    d = json.loads(path.read_text())
    runs = d["runs"]
    none = next((r for r in runs if r["method"] == "none"), None)
    cols = [(h, k) for h, k in COLS if k is None or k in ("path", "tv", "model") and none is not None
            or k in ("path", "tv", "model") or any(r.get(k) is not None for r in runs)]
    cols = [(h, k) for h, k in cols if not (k == "path" and none and none.get("path_error_mean") is None)
            and not (k == "model" and all(r.get("online_update_ms_median") is None for r in runs))
            and not (k is None and none is None)]
    L += [f"## `{name}`: {what}", "", f"`{cmd.replace('SAFETY', SAFETY)}` ("
          f"{d['steps']} steps, seed {d['seed']}, variant `{d['variant']}`, made at `{MADE_AT.get(name, DEFAULT_COMMIT)}`)", "",
          "| method | " + " | ".join(h for h, _ in cols) + " |", "|:---|" + "---:|" * len(cols)]
    for r in runs:
        cells = []
        for h, k in cols:
            if k is None:
                v = r["tracking_error_mean"] / none["tracking_error_mean"] if none and none["tracking_error_mean"] else None
                cells.append(f"{fmt(v)}×" if v is not None else "—")
            elif k == "path":
                v = r.get("path_error_mean")
                cells.append(f"{fmt(v / none['path_error_mean'])}×" if v is not None and none else "—")
            elif k == "tv":
                cells.append(f"{fmt(r['action_total_variation'] / none['action_total_variation'])}×" if none else "—")
            elif k == "world_constraint_tube_coverage":
                v = r.get(k)
                cells.append(", ".join(fmt(x) for x in v.values()) if v else "—")
            elif k == "model":
                cells.append(f"{fmt(r.get('model_error_first'))} → {fmt(r.get('model_error_last'))}")
            else:
                cells.append(fmt(r.get(k)))
        L.append(f"| `{r['method']}` | " + " | ".join(cells) + " |")
    L.append("")
MAP = ROOT / "cruise-map-safe"   # #30: the cruise shift map with +safe (one folder per point)
if MAP.is_dir():
    points = sorted(MAP.glob("cruise-map-*/metrics.json"))
    L += ["## `cruise-map-safe`: #30: the cruise shift map (v_set × ego lag) with `+safe`", "",
          f"`{MAP_CMD}` ({len(points)} points, the full 2000 steps, seed 0, the deploy surrogates at every "
          f"point, made at `{MADE_AT['cruise-map-safe']}`; each point's metrics.json is in its folder)", "",
          "![the map: tracking ratio to π* per point, collisions marked](cruise-map-safe/map-cruise-vset-egolag.png)", "",
          "| point | method | collided | min gap (m) | tracking ratio to π* | +safe interventions | +safe ms | "
          "world reach coverage |",
          "|:---|:---|---:|---:|---:|---:|---:|---:|"]
    per_method = {}
    for path in points:
        d = json.loads(path.read_text())
        point = ", ".join(f"{k} = {v}" for k, v in re.findall(r"([a-z_]+)=([0-9.]+)", path.parent.name))
        none = next(r for r in d["runs"] if r["method"] == "none")
        for r in d["runs"]:
            ratio = r["tracking_error_mean"] / none["tracking_error_mean"]
            per_method.setdefault(r["method"], []).append((bool(r.get("collided")), r.get("min_gap_m"), ratio))
            L.append(f"| {point} | `{r['method']}` | {fmt(r.get('collided'))} | {fmt(r.get('min_gap_m'))} | "
                     f"{fmt(ratio)}× | {fmt(r.get('safety_interventions'))} | {fmt(r.get('safety_ms_median'))} | "
                     f"{fmt(r.get('world_reach_coverage'))} |")
    L += ["", "Per method over the points (collisions, smallest gap, tracking ratio to π\\* from best to worst):", ""]
    for m, rows in per_method.items():
        L.append(f"- `{m}`: {sum(c for c, _, _ in rows)} of {len(rows)} points collided, smallest gap "
                 f"{fmt(min(g for _, g, _ in rows))} m, tracking {fmt(min(r for _, _, r in rows))}–"
                 f"{fmt(max(r for _, _, r in rows))}× π\\*")
    L.append("")
(ROOT / "README.md").write_text("\n".join(L))
print("wrote", ROOT / "README.md")
