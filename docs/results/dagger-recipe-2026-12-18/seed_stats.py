"""The DAgger recipe comparison's statistics from a `pidrive drive` per_route.csv.

Drivers named bc, demo_s0..2 and strong_s0..2. Prints each recipe's mean paired difference to BC,
with a 95% bootstrap that resamples seeds and routes together, the same on the routes a run's
`best/` was not chosen on (18 and up), the stronger recipe against the demo's, and the means by kind
and the infractions.
Usage: python3 seed_stats.py per_route.csv
"""
import csv, random, statistics, sys, collections
rows = list(csv.DictReader(open(sys.argv[1])))
score = {(r['driver'], int(r['route'])): float(r['driving_score']) for r in rows}
kind = {int(r['route']): r['kind'] for r in rows}
routes = sorted({int(r['route']) for r in rows})
def recipe(prefix):
    return sorted({d for d, _ in score if d.startswith(prefix)})
rng = random.Random(0)
def boot(seeds, base='bc', n=4000, routes=routes):
    # paired difference to the base driver, resampling seeds and routes
    stats = []
    for _ in range(n):
        ss = [rng.choice(seeds) for _ in seeds]
        rr = [rng.choice(routes) for _ in routes]
        stats.append(statistics.mean(score[(s, r)] - score[(base, r)] for s in ss for r in rr))
    stats.sort()
    return stats[int(0.025 * n)], stats[int(0.975 * n)]
print('driver means:', {d: round(statistics.mean(score[(d, r)] for r in routes), 3) for d in sorted({d for d, _ in score})})
for prefix in ('demo_s', 'strong_s'):
    seeds = recipe(prefix)
    m = statistics.mean(score[(s, r)] - score[('bc', r)] for s in seeds for r in routes)
    lo, hi = boot(seeds)
    print(f'{prefix} {seeds}: mean paired difference to BC {m:+.3f} [{lo:+.3f}, {hi:+.3f}] (seeds and routes resampled)')
    unseen = [r for r in routes if r >= 18]
    m = statistics.mean(score[(s, r)] - score[('bc', r)] for s in seeds for r in unseen)
    lo, hi = boot(seeds, routes=unseen)
    print(f'{prefix} on the {len(unseen)} routes best/ was not chosen on: {m:+.3f} [{lo:+.3f}, {hi:+.3f}]')
# strong vs demo, seed-paired by index
sd, ss = recipe('demo_s'), recipe('strong_s')
diffs = []
for _ in range(4000):
    pick = [rng.randrange(len(ss)) for _ in ss]
    pick2 = [rng.randrange(len(sd)) for _ in sd]
    rr = [rng.choice(routes) for _ in routes]
    diffs.append(statistics.mean(score[(ss[i], r)] for i in pick for r in rr) - statistics.mean(score[(sd[j], r)] for j in pick2 for r in rr))
diffs.sort()
m = statistics.mean(score[(s, r)] for s in ss for r in routes) - statistics.mean(score[(s, r)] for s in sd for r in routes)
print(f'strong − demo recipe: {m:+.3f} [{diffs[100]:+.3f}, {diffs[3900]:+.3f}]')
# per kind, mean over seeds
kinds = sorted(set(kind.values()))
print('kind\t' + '\t'.join(['bc', 'demo', 'strong']))
for k in kinds:
    rk = [r for r in routes if kind[r] == k]
    vals = [statistics.mean(score[('bc', r)] for r in rk)] + [statistics.mean(score[(s, r)] for s in recipe(p) for r in rk) for p in ('demo_s', 'strong_s')]
    print(k + '\t' + '\t'.join(f'{v:.2f}' for v in vals))
# infractions
for d in ['bc'] + recipe('demo_s') + recipe('strong_s'):
    rs = [r for r in rows if r['driver'] == d]
    f = lambda key: sum(x[key] == 'true' for x in rs) / len(rs)
    print(d, 'collision', round(f('collision_vehicle'), 3), 'off_road', round(f('off_road'), 3), 'timeout', round(f('timeout'), 3), 'deviation', round(f('route_deviation'), 3))
