"""Drivers from several `pidrive drive` per_route.csv files, on the same routes, against a baseline.

Usage: python3 paired_stats.py BASE_CSV:BASE_DRIVER CSV:DRIVER [CSV:DRIVER ...]
Prints each driver's mean strict driving score with a 95% bootstrap interval over routes, its
paired difference from the baseline (routes resampled together), the means by scenario kind,
and the share of routes with an at-fault collision, off-road and a timeout.
"""
import csv, random, statistics, sys

specs = [a.rsplit(':', 1) for a in sys.argv[1:]]
drivers = []
for path, name in specs:
    rows = {int(r['route']): r for r in csv.DictReader(open(path)) if r['driver'] == name}
    assert rows, f'{path} has no driver {name}'
    drivers.append((name, rows))
routes = sorted(drivers[0][1])
assert all(sorted(d) == routes for _, d in drivers), 'the files drive different routes'
kinds = sorted({drivers[0][1][r]['kind'] for r in routes})
score = lambda d, r: float(d[r]['driving_score'])
rng = random.Random(0)


def interval(f, n=4000):
    out = sorted(statistics.mean(f(r) for r in (rng.choice(routes) for _ in routes)) for _ in range(n))
    return out[int(0.025 * n)], out[int(0.975 * n)]


base_name, base = drivers[0]
for name, d in drivers:
    m = statistics.mean(score(d, r) for r in routes)
    lo, hi = interval(lambda r: score(d, r))
    line = f'{name}: {m:.3f} [{lo:.3f}, {hi:.3f}]'
    if d is not base:
        diff = statistics.mean(score(d, r) - score(base, r) for r in routes)
        lo, hi = interval(lambda r: score(d, r) - score(base, r))
        line += f'  − {base_name}: {diff:+.3f} [{lo:+.3f}, {hi:+.3f}]'
    share = lambda key: sum(d[r][key] == 'true' for r in routes) / len(routes)
    line += f'  at-fault {share("at_fault_collision"):.0%} off-road {share("off_road"):.0%} timeout {share("timeout"):.0%}'
    print(line)
print('kind\t' + '\t'.join(n for n, _ in drivers))
for k in kinds:
    rk = [r for r in routes if base[r]['kind'] == k]
    cells = []
    for _, d in drivers:
        c = sum(d[r]['at_fault_collision'] == 'true' for r in rk)
        cells.append(f'{statistics.mean(score(d, r) for r in rk):.2f} (C{c})')
    print(k + '\t' + '\t'.join(cells))
