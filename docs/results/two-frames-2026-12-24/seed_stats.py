"""Two-frame against one-frame BC over training seeds, from one `pidrive drive` per_route.csv per seed.

Each CSV holds the drivers `bc` (one frame) and `bc_two_frames` (two frames), trained with the
same seed on the same data; the seeds' CSVs drive the same validation routes. Prints each
driver's mean per seed and over seeds, the mean paired difference with a 95% bootstrap that
resamples seeds and routes together, per-seed intervals over routes, the means by kind and the
infractions.
Usage: python3 seed_stats.py A B [per_route.csv ...]   (drivers A and B; B − A is reported)
"""
import csv, random, statistics, sys

a_name, b_name, paths = sys.argv[1], sys.argv[2], sys.argv[3:]
runs = []
for p in paths:
    rows = list(csv.DictReader(open(p)))
    runs.append({(r['driver'], int(r['route'])): r for r in rows})
routes = sorted({r for _, r in runs[0]})
kind = {r: runs[0][('expert', r)]['kind'] for r in routes}
rng = random.Random(0)
score = lambda run, d, r: float(run[(d, r)]['driving_score'])


def boot(rs, n=4000):
    out = []
    for _ in range(n):
        pick = [rng.choice(rs) for _ in rs]
        rr = [rng.choice(routes) for _ in routes]
        out.append(statistics.mean(score(k, b_name, r) - score(k, a_name, r) for k in pick for r in rr))
    out.sort()
    return out[int(0.025 * n)], out[int(0.975 * n)]


for i, (p, run) in enumerate(zip(paths, runs)):
    m = {d: statistics.mean(score(run, d, r) for r in routes) for d in (a_name, b_name)}
    lo, hi = boot([run])
    print(f'{p}: {a_name} {m[a_name]:.3f}  {b_name} {m[b_name]:.3f}  '
          f'difference {m[b_name] - m[a_name]:+.3f} [{lo:+.3f}, {hi:+.3f}] (routes resampled)')
for d in (a_name, b_name):
    print(f'{d}: mean over seeds {statistics.mean(score(k, d, r) for k in runs for r in routes):.3f}')
m = statistics.mean(score(k, b_name, r) - score(k, a_name, r) for k in runs for r in routes)
lo, hi = boot(runs)
print(f'{b_name} − {a_name} over {len(runs)} seeds: {m:+.3f} [{lo:+.3f}, {hi:+.3f}] (seeds and routes resampled)')
print('kind\t' + a_name + '\t' + b_name)
for k in sorted(set(kind.values())):
    rk = [r for r in routes if kind[r] == k]
    v = [statistics.mean(score(run, d, r) for run in runs for r in rk) for d in (a_name, b_name)]
    print(f'{k}\t{v[0]:.2f}\t{v[1]:.2f}')
for d in (a_name, b_name):
    rs = [run[(d, r)] for run in runs for r in routes]
    f = lambda key: sum(x[key] == 'true' for x in rs) / len(rs)
    print(d, 'at-fault collision', round(f('at_fault_collision'), 3), 'off_road', round(f('off_road'), 3),
          'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
