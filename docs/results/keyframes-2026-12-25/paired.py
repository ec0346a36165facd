"""Each driver's mean strict score beside the base driver's, and the mean paired difference over the
routes both drove with its 95% bootstrap interval (4,000 resamples of routes, seed 0).

    python3 paired.py per_route.csv BASE_DRIVER
"""
import csv, sys, random
rows = list(csv.DictReader(open(sys.argv[1])))
base = sys.argv[2]
by = {}
for r in rows:
    by.setdefault(r['driver'], {})[int(r['route'])] = float(r['driving_score'])
rng = random.Random(0)
for d, sc in by.items():
    if d == base: continue
    common = sorted(set(sc) & set(by[base]))
    diffs = [sc[k] - by[base][k] for k in common]
    n = len(diffs); m = sum(diffs)/n
    bs = sorted(sum(diffs[rng.randrange(n)] for _ in range(n))/n for _ in range(4000))
    print(f"{d:28s} mean {sum(sc[k] for k in common)/n:.3f}  vs {base}: {m:+.3f} [{bs[100]:+.3f}, {bs[3899]:+.3f}]  n={n}")
