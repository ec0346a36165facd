"""Three against six DAgger rounds, from a `pidrive drive` per_route.csv.

Drivers: bc (the common initialisation), r3_s0..2 (three rounds, seeds 0-2) and r6_s0..2 (six
rounds). Prints each driver's mean, each recipe's mean paired difference to BC and six rounds
against three, with 95% bootstrap intervals that resample seeds and routes together (4,000
resamples), then means by kind and the infractions.
Usage: python3 round_stats.py per_route.csv
"""
import csv, random, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
score = {(r['driver'], int(r['route'])): float(r['driving_score']) for r in rows}
kind = {int(r['route']): r['kind'] for r in rows}
routes = sorted({int(r['route']) for r in rows})
drivers = sorted({d for d, _ in score})
recipe = lambda p: [d for d in drivers if d.startswith(p)]
rng = random.Random(0)
mean = statistics.mean


def interval(stat, seeds_a, seeds_b, n=4000):
    # resample the seeds of each recipe (paired by index when both are recipes) and the routes
    out = []
    for _ in range(n):
        pick = [rng.randrange(len(seeds_a)) for _ in seeds_a]
        rr = [rng.choice(routes) for _ in routes]
        out.append(stat([seeds_a[i] for i in pick], [seeds_b[i] for i in pick] if seeds_b else None, rr))
    out.sort()
    return out[int(0.025 * n)], out[int(0.975 * n)]


def vs_bc(seeds, _, rr):
    return mean(score[(s, r)] - score[('bc', r)] for s in seeds for r in rr)


def six_vs_three(six, three, rr):
    return mean(score[(a, r)] - score[(b, r)] for a, b in zip(six, three) for r in rr)


print('means:', {d: round(mean(score[(d, r)] for r in routes), 3) for d in drivers})
r3, r6 = recipe('r3_s'), recipe('r6_s')
for name, seeds in (('three rounds', r3), ('six rounds', r6)):
    lo, hi = interval(vs_bc, seeds, None)
    print(f'{name} − BC: {vs_bc(seeds, None, routes):+.3f} [{lo:+.3f}, {hi:+.3f}]')
lo, hi = interval(six_vs_three, r6, r3)
print(f'six − three rounds (seed-paired): {six_vs_three(r6, r3, routes):+.3f} [{lo:+.3f}, {hi:+.3f}]')
print('kind\tbc\tthree\tsix')
for k in sorted(set(kind.values())):
    rk = [r for r in routes if kind[r] == k]
    vals = [mean(score[('bc', r)] for r in rk)] + [mean(score[(s, r)] for s in rs for r in rk) for rs in (r3, r6)]
    print(k + '\t' + '\t'.join(f'{v:.2f}' for v in vals))
for d in ['bc'] + r3 + r6:
    rs = [r for r in rows if r['driver'] == d]
    f = lambda key: sum(x[key] == 'true' for x in rs) / len(rs)
    print(d, 'at-fault collision', round(f('at_fault_collision'), 3), 'off_road', round(f('off_road'), 3),
          'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
