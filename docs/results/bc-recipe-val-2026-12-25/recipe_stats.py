"""The demo's BC recipe against two of its choices undone, over training seeds 0-2, on the
validation split: `ema0` (no weight average, ema_decay = 0) and `novis` (no vision stage: the
tower from its random init, trained in BC). Reads `pidrive eval`'s per_clip.csv (deterministic,
noise scale 0) and `pidrive drive`'s merged per_route.csv; models/drivers bc_s0..2, ema0_s0..2,
novis_s0..2. Prints each model's mean ADE and strict driving score, and for each arm the mean
seed-paired difference arm − bc with a 95% bootstrap interval resampling seeds and clips (or
routes) together (4,000 resamples), the kinds, the infractions.
Usage: python3 recipe_stats.py per_clip.csv per_route.csv
"""
import csv, random, statistics, sys
mean = statistics.mean
seeds = lambda p: [f'{p}_s{i}' for i in range(3)]
arms = ('ema0', 'novis')


def table(path, unit, key, value):
    rows = list(csv.DictReader(open(path)))
    return {(r[key], r[unit]): float(r[value]) for r in rows}, rows


def paired(t, a, b, units):
    return mean(t[(x, u)] - t[(y, u)] for x, y in zip(a, b) for u in units)


def interval(t, a, b, units, rng, n=4000):
    out = []
    for _ in range(n):
        pick = [rng.randrange(len(a)) for _ in a]
        uu = [rng.choice(units) for _ in units]
        out.append(paired(t, [a[i] for i in pick], [b[i] for i in pick], uu))
    out.sort()
    return out[int(0.025 * n)], out[int(0.975 * n)]


def report(name, t, units, rng):
    print(name, {m: round(mean(t[(m, u)] for u in units), 3) for p in ('bc',) + arms for m in seeds(p)})
    for arm in arms:
        lo, hi = interval(t, seeds(arm), seeds('bc'), units, rng)
        print(f'  {arm} − bc: {paired(t, seeds(arm), seeds("bc"), units):+.3f} [{lo:+.3f}, {hi:+.3f}]')


rng = random.Random(0)
ade, _ = table(sys.argv[1], 'clip_id', 'model', 'ade')
clips = sorted({c for m, c in ade if m == 'bc_s0'})
report(f'open loop, mean ADE (m), {len(clips)} clips', ade, clips, rng)
ds, rows = table(sys.argv[2], 'route', 'driver', 'driving_score')
routes = sorted({r for d, r in ds if d == 'bc_s0'}, key=int)
report(f'closed loop, strict score, {len(routes)} routes', ds, routes, rng)
kind = {r['route']: r['kind'] for r in rows}
print('kind\t' + '\t'.join(('bc',) + arms))
for k in sorted(set(kind.values())):
    rk = [r for r in routes if kind[r] == k]
    print(k + '\t' + '\t'.join(f'{mean(ds[(s, r)] for s in seeds(p) for r in rk):.2f}' for p in ('bc',) + arms))
for p in ('bc',) + arms:
    for d in seeds(p):
        rs = [r for r in rows if r['driver'] == d]
        f = lambda key: round(sum(x[key] == 'true' for x in rs) / len(rs), 3)
        print(d, 'at-fault collision', f('at_fault_collision'), 'off_road', f('off_road'), 'timeout', f('timeout'),
              'deviation', f('route_deviation'))
