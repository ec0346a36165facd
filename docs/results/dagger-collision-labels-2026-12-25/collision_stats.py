"""Three-round DAgger with and without the labels of the states the expert collides from
(`label_collisions`), from the merged per_route.csv of this folder.

Drivers: r3_s0..2 (the recipe as it was, training seeds 0-2, from one BC), lc_r3_s0..2 (the
same with label_collisions = true) and lckf10_r3_s0..2 (label_collisions and keyframe_weight =
10). Prints each driver's mean strict score, the mean seed-paired differences lc − r3 and
lckf10 − r3 with 95% bootstrap intervals that resample seeds and routes together (4,000
resamples), the same on the 24 lead routes and on the 12 junction right turns, means by kind,
and the infractions.
Usage: python3 collision_stats.py per_route.csv
"""
import csv, random, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
score = {(r['driver'], int(r['route'])): float(r['driving_score']) for r in rows}
kind = {int(r['route']): r['kind'] for r in rows}
routes = sorted({int(r['route']) for r in rows})
leads = [r for r in routes if kind[r] in ('lead_brakes', 'stopped_vehicle')]
rights = [r for r in routes if kind[r] == 'junction_right']
rng = random.Random(0)
mean = statistics.mean
seeds = lambda p: [f'{p}_s{i}' for i in range(3)]


def paired(a, b, rr):
    return mean(score[(x, r)] - score[(y, r)] for x, y in zip(a, b) for r in rr)


def interval(a, b, pool, n=4000):
    out = []
    for _ in range(n):
        pick = [rng.randrange(len(a)) for _ in a]
        rr = [rng.choice(pool) for _ in pool]
        out.append(paired([a[i] for i in pick], [b[i] for i in pick], rr))
    out.sort()
    return out[int(0.025 * n)], out[int(0.975 * n)]


arms = ('r3', 'lc_r3', 'lckf10_r3')
drivers = [d for p in arms for d in seeds(p)]
print('means:', {d: round(mean(score[(d, r)] for r in routes), 3) for d in drivers})
for arm in arms[1:]:
    for name, pool in (('all routes', routes), ('lead routes', leads), ('junction right', rights)):
        lo, hi = interval(seeds(arm), seeds('r3'), pool)
        print(f'{arm} − r3, {name} ({len(pool)}): {paired(seeds(arm), seeds("r3"), pool):+.3f} [{lo:+.3f}, {hi:+.3f}]')
print('kind\t' + '\t'.join(arms))
for k in sorted(set(kind.values()), key=lambda k: min(r for r in routes if kind[r] == k)):
    rk = [r for r in routes if kind[r] == k]
    vals = [mean(score[(s, r)] for s in seeds(p) for r in rk) for p in arms]
    print(k + '\t' + '\t'.join(f'{v:.2f}' for v in vals))
for d in drivers:
    rs = [r for r in rows if r['driver'] == d]
    f = lambda key, sub=rs: sum(x[key] == 'true' for x in sub) / len(sub)
    lead_rows = [x for x in rs if int(x['route']) in leads]
    print(d, 'at-fault collision', round(f('at_fault_collision'), 3),
          'on leads', round(f('at_fault_collision', lead_rows), 3), 'off_road', round(f('off_road'), 3),
          'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
