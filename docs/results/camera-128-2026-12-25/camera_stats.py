"""64 px against 128 px cameras, from the merged per_route.csv of this folder.

Drivers: bc_64_s0..2 and bc_128_s0..2 (BC, training seeds 0-2, each at its camera), r3_64_s0..2
and r3_128_s0..2 (three DAgger rounds, seeds 0-2, from the seed-0 BC of the same camera). Prints
each driver's mean strict score; for BC and for DAgger the mean seed-paired difference 128 − 64
with a 95% bootstrap interval that resamples seeds and routes together (4,000 resamples); each
DAgger's difference to its own BC; means by kind; the infractions.
Usage: python3 camera_stats.py per_route.csv
"""
import csv, random, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
score = {(r['driver'], int(r['route'])): float(r['driving_score']) for r in rows}
kind = {int(r['route']): r['kind'] for r in rows}
routes = sorted({int(r['route']) for r in rows})
rng = random.Random(0)
mean = statistics.mean
seeds = lambda p: [f'{p}_s{i}' for i in range(3)]


def paired(a, b, rr):
    return mean(score[(x, r)] - score[(y, r)] for x, y in zip(a, b) for r in rr)


def interval(a, b, n=4000):
    out = []
    for _ in range(n):
        pick = [rng.randrange(len(a)) for _ in a]
        rr = [rng.choice(routes) for _ in routes]
        out.append(paired([a[i] for i in pick], [b[i] for i in pick], rr))
    out.sort()
    return out[int(0.025 * n)], out[int(0.975 * n)]


drivers = seeds('bc_64') + seeds('bc_128') + seeds('r3_64') + seeds('r3_128')
print('means:', {d: round(mean(score[(d, r)] for r in routes), 3) for d in drivers})
for name, a, b in (('BC 128 − 64', seeds('bc_128'), seeds('bc_64')),
                   ('DAgger 128 − 64', seeds('r3_128'), seeds('r3_64')),
                   ('DAgger 64 − its BC', seeds('r3_64'), ['bc_64_s0'] * 3),
                   ('DAgger 128 − its BC', seeds('r3_128'), ['bc_128_s0'] * 3)):
    lo, hi = interval(a, b)
    print(f'{name}: {paired(a, b, routes):+.3f} [{lo:+.3f}, {hi:+.3f}]')
print('kind\t' + '\t'.join(('bc_64', 'bc_128', 'r3_64', 'r3_128')))
for k in sorted(set(kind.values()), key=lambda k: min(r for r in routes if kind[r] == k)):
    rk = [r for r in routes if kind[r] == k]
    vals = [mean(score[(s, r)] for s in seeds(p) for r in rk) for p in ('bc_64', 'bc_128', 'r3_64', 'r3_128')]
    print(k + '\t' + '\t'.join(f'{v:.2f}' for v in vals))
for d in drivers:
    rs = [r for r in rows if r['driver'] == d]
    f = lambda key: sum(x[key] == 'true' for x in rs) / len(rs)
    print(d, 'at-fault collision', round(f('at_fault_collision'), 3), 'off_road', round(f('off_road'), 3),
          'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
