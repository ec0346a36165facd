"""Three DAgger seeds against their BC init on the test routes, from a `pidrive drive` per_route.csv.

Drivers named bc, constant_velocity and dagger_s0..2 (one BC init, three DAgger seeds). Prints each
driver's mean, the DAgger seeds' mean paired difference to BC and to constant velocity with a 95%
bootstrap that resamples seeds and routes together, per-seed paired intervals over routes, the
means by kind and the infractions.
Usage: python3 seed_stats.py per_route.csv
"""
import csv, random, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
score = {(r['driver'], int(r['route'])): float(r['driving_score']) for r in rows}
kind = {int(r['route']): r['kind'] for r in rows}
routes = sorted({int(r['route']) for r in rows})
drivers = sorted({d for d, _ in score})
seeds = [d for d in drivers if d.startswith('dagger_s')]
rng = random.Random(0)


def boot(ss, base, n=4000):
    """Paired difference of the seeds `ss` to `base`, resampling seeds and routes."""
    stats = []
    for _ in range(n):
        pick = [rng.choice(ss) for _ in ss]
        rr = [rng.choice(routes) for _ in routes]
        stats.append(statistics.mean(score[(s, r)] - score[(base, r)] for s in pick for r in rr))
    stats.sort()
    return stats[int(0.025 * n)], stats[int(0.975 * n)]


print('driver means:', {d: round(statistics.mean(score[(d, r)] for r in routes), 3) for d in drivers})
for base in ('bc', 'constant_velocity'):
    m = statistics.mean(score[(s, r)] - score[(base, r)] for s in seeds for r in routes)
    lo, hi = boot(seeds, base)
    print(f'DAgger {seeds} − {base}: {m:+.3f} [{lo:+.3f}, {hi:+.3f}] (seeds and routes resampled)')
    for s in seeds:
        lo, hi = boot([s], base)
        m = statistics.mean(score[(s, r)] - score[(base, r)] for r in routes)
        print(f'  {s} − {base}: {m:+.3f} [{lo:+.3f}, {hi:+.3f}] (routes resampled)')
print('kind\t' + '\t'.join(['constant_velocity', 'bc'] + seeds + ['dagger mean']))
for k in sorted(set(kind.values())):
    rk = [r for r in routes if kind[r] == k]
    vals = [statistics.mean(score[(d, r)] for r in rk) for d in ['constant_velocity', 'bc'] + seeds]
    vals.append(statistics.mean(vals[2:]))
    print(k + '\t' + '\t'.join(f'{v:.2f}' for v in vals))
for d in ['constant_velocity', 'bc'] + seeds:
    rs = [r for r in rows if r['driver'] == d]
    f = lambda key: sum(x[key] == 'true' for x in rs) / len(rs)
    print(d, 'at-fault collision', round(f('at_fault_collision'), 3), 'off_road', round(f('off_road'), 3),
          'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
