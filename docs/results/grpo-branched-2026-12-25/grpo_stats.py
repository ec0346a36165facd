#!/usr/bin/env python3
"""Closed-loop GRPO against its initial policy, seed-paired, from one drive's per_route.csv.

Drivers are named ARM_sS (ARM: init or an arm, S: the training seed); arm S started from init_sS.
Per arm: the mean strict driving score; the mean over seeds of the per-route paired difference
to init, with a two-level 95% bootstrap (resample the seeds, and the routes once per replicate,
the same routes for every seed); its relative size; collision / off-road / deviation rates; and the
paired difference by scenario kind.

    grpo_stats.py DRIVE_DIR ARM [ARM ...]
"""
import csv
import random
import sys
from collections import defaultdict


def load(drive_dir):
    rows = defaultdict(dict)
    with open(f"{drive_dir}/per_route.csv") as f:
        for r in csv.DictReader(f):
            rows[r["driver"]][int(r["route"])] = r
    return rows


def mean(xs):
    return sum(xs) / len(xs)


def paired(rows, arm, seeds, routes, resamples=2000, seed=0):
    def stat(ss, rs):
        return mean([mean([float(rows[f"{arm}_s{s}"][r]["driving_score"]) - float(rows[f"init_s{s}"][r]["driving_score"]) for r in rs]) for s in ss])

    rng = random.Random(seed)
    point = stat(seeds, routes)
    boots = sorted(stat([rng.choice(seeds) for _ in seeds], [rng.choice(routes) for _ in routes]) for _ in range(resamples))
    return point, boots[int(0.025 * resamples)], boots[int(0.975 * resamples) - 1]


def rate(rows, arm, seeds, key):
    vals = [rows[f"{arm}_s{s}"][r][key] == "true" for s in seeds for r in rows[f"{arm}_s{s}"]]
    return mean(vals)


def main():
    drive, arms = sys.argv[1], sys.argv[2:]
    rows = load(drive)
    seeds = sorted({d.rsplit("_s", 1)[1] for d in rows if d.startswith("init_s")})
    routes = sorted(rows[f"init_s{seeds[0]}"])
    print(f"{len(routes)} routes, seeds {', '.join(seeds)}\n")
    print("| driver | mean score | per seed | − init [95% CI] | relative | collision | off road | deviation |")
    print("|---|---|---|---|---|---|---|---|")
    init_mean = mean([float(rows[f"init_s{s}"][r]["driving_score"]) for s in seeds for r in routes])
    for arm in ["init"] + arms:
        per_seed = [mean([float(rows[f"{arm}_s{s}"][r]["driving_score"]) for r in routes]) for s in seeds]
        cells = [arm, f"{mean(per_seed):.3f}", " / ".join(f"{x:.3f}" for x in per_seed)]
        if arm == "init":
            cells += ["—", "—"]
        else:
            p, lo, hi = paired(rows, arm, seeds, routes)
            cells += [f"{p:+.3f} [{lo:+.3f}, {hi:+.3f}]", f"{p / init_mean:+.1%}"]
        cells += [f"{rate(rows, arm, seeds, k):.1%}" for k in ("collision_vehicle", "off_road", "route_deviation")]
        print("| " + " | ".join(cells) + " |")
    kinds = sorted({rows[f"init_s{seeds[0]}"][r]["kind"] for r in routes})
    print("\nBy kind (mean score over seeds; paired difference to init with its 95% interval):\n")
    print("| kind | routes | init | " + " | ".join(arms) + " |")
    print("|---|---|---|" + "---|" * len(arms))
    for k in kinds:
        rs = [r for r in routes if rows[f"init_s{seeds[0]}"][r]["kind"] == k]
        init_k = mean([float(rows[f"init_s{s}"][r]["driving_score"]) for s in seeds for r in rs])
        cells = [k, str(len(rs)), f"{init_k:.3f}"]
        for arm in arms:
            m = mean([float(rows[f"{arm}_s{s}"][r]["driving_score"]) for s in seeds for r in rs])
            p, lo, hi = paired(rows, arm, seeds, rs)
            cells.append(f"{m:.3f} ({p:+.3f} [{lo:+.3f}, {hi:+.3f}])")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
