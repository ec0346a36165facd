#!/usr/bin/env python3
"""DAgger minus BC across training seeds, from scripts/dagger-seeds.sh's folders.

Per seed: the mean per-route difference of the strict driving score on the same test routes, with
a percentile bootstrap over routes; pooled: the mean over seeds of the per-seed means, with a
two-level bootstrap: resample the seeds, and resample the routes once per replicate, the same
routes for every seed (every seed drives the same routes, so route effects are shared). Also each model's
collision and off-road rates, and the open-loop ADE (test clips) with its relative change.

    scripts/paired_seeds.py OUT_DIR SEED [SEED ...]
"""
import csv
import json
import random
import sys


def per_route(drive_dir):
    scores = {}
    with open(f"{drive_dir}/per_route.csv") as f:
        for row in csv.DictReader(f):
            scores.setdefault(row["driver"], {})[int(row["route"])] = row
    return scores


def ci(values, fn, resamples=2000, seed=0):
    rng = random.Random(seed)
    stats = sorted(fn([rng.choice(values) for _ in values]) for _ in range(resamples))
    return stats[int(0.025 * resamples)], stats[int(0.975 * resamples) - 1]


def mean(xs):
    return sum(xs) / len(xs)


def main():
    out, seeds = sys.argv[1], sys.argv[2:]
    rows, diffs = [], {}
    for s in seeds:
        runs = per_route(f"{out}/seed{s}/drive")
        bc, dg = runs["bc"], runs["dagger"]
        common = sorted(set(bc) & set(dg))
        d = [float(dg[r]["driving_score"]) - float(bc[r]["driving_score"]) for r in common]
        diffs[s] = d
        ev = json.load(open(f"{out}/seed{s}/eval/report.json"))["models"]
        rate = lambda runs, key: mean([runs[r][key] == "true" for r in common])
        rows.append({
            "seed": s,
            "routes": len(common),
            "bc": mean([float(bc[r]["driving_score"]) for r in common]),
            "dagger": mean([float(dg[r]["driving_score"]) for r in common]),
            "diff": mean(d),
            "ci": ci(d, mean, seed=int(s)),
            "coll": (rate(bc, "collision_vehicle"), rate(dg, "collision_vehicle")),
            "off": (rate(bc, "off_road"), rate(dg, "off_road")),
            "ade": (ev["bc"]["ade_mean"], ev["dagger"]["ade_mean"]),
        })
    routes = {len(d) for d in diffs.values()}
    assert len(routes) == 1, f"the seeds drove different route sets: {routes}"
    n = routes.pop()
    rng = random.Random(1)
    pooled = []
    for _ in range(2000):
        picked = [rng.choice(seeds) for _ in seeds]
        idx = [rng.randrange(n) for _ in range(n)]
        pooled.append(mean([mean([diffs[s][i] for i in idx]) for s in picked]))
    pooled.sort()
    print("| seed | routes | BC strict DS | DAgger strict DS | DAgger − BC | 95% CI (routes) | vehicle collisions BC → DAgger | off-road BC → DAgger | open-loop ADE BC → DAgger (m) |")
    print("|---|---:|---:|---:|---:|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['routes']} | {r['bc']:.3f} | {r['dagger']:.3f} | {r['diff']:+.3f} | "
              f"[{r['ci'][0]:+.3f}, {r['ci'][1]:+.3f}] | {100*r['coll'][0]:.0f}% → {100*r['coll'][1]:.0f}% | "
              f"{100*r['off'][0]:.0f}% → {100*r['off'][1]:.0f}% | {r['ade'][0]:.2f} → {r['ade'][1]:.2f} "
              f"({100*(r['ade'][1]/r['ade'][0]-1):+.1f}%) |")
    m = mean([r["diff"] for r in rows])
    print(f"\nPooled over {len(seeds)} seeds: DAgger − BC = {m:+.3f}, 95% CI "
          f"[{pooled[int(0.025*2000)]:+.3f}, {pooled[int(0.975*2000)-1]:+.3f}] "
          "(two-level bootstrap: seeds, and one route resample shared by the seeds).")


if __name__ == "__main__":
    main()
