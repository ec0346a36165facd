"""Seed-paired comparisons of arms against a baseline, from `pidrive drive`'s per_route.csv or
`pidrive eval`'s per_clip.csv files.

Each argument is FILE:PREFIX[:LABEL]; the first is the baseline. An arm's drivers (models) are
PREFIX_s0, PREFIX_s1, PREFIX_s2 in FILE (or, for PREFIX ending in '!', the one driver PREFIX
for all three); seed i of an arm is paired with seed i of the baseline
on the same route (clip). Prints every driver's mean, and each arm's mean paired difference from
the baseline with a 95% bootstrap interval resampling seeds and routes (clips) together (4,000
resamples, seed 0); for drives also the mean score per kind and the infraction rates.
Usage: python3 paired_stats.py BASE_FILE:PREFIX ARM_FILE:PREFIX[:LABEL] ...
"""
import csv, random, statistics, sys
mean = statistics.mean


def load(spec):
    parts = spec.split(':')
    path, prefix = parts[0], parts[1]
    label = parts[2] if len(parts) > 2 else prefix
    rows = list(csv.DictReader(open(path)))
    drive = 'route' in rows[0]
    key, unit, value = ('driver', 'route', 'driving_score') if drive else ('model', 'clip_id', 'ade')
    # PREFIX! names one driver that stands for all three seeds (a single initialisation
    # against the three seeds fine-tuned from it).
    seeds = [prefix[:-1]] * 3 if prefix.endswith('!') else [f'{prefix}_s{i}' for i in range(3)]
    table = {(r[key], r[unit]): float(r[value]) for r in rows if r[key] in seeds}
    units = sorted({u for _, u in table})
    assert all((s, u) in table for s in seeds for u in units), f'{spec}: missing rows'
    return dict(label=label, seeds=seeds, t=table, units=units, drive=drive,
                rows=[r for r in rows if r[key] in seeds])


def diff(a, b, pick, units):
    return mean(a['t'][(a['seeds'][i], u)] - b['t'][(b['seeds'][i], u)] for i in pick for u in units)


def interval(a, b, rng, n=4000):
    out = sorted(diff(a, b, [rng.randrange(3) for _ in range(3)], [rng.choice(a['units']) for _ in a['units']])
                 for _ in range(n))
    return out[int(0.025 * n)], out[int(0.975 * n)]


arms = [load(s) for s in sys.argv[1:]]
base, rng = arms[0], random.Random(0)
assert all(a['units'] == base['units'] for a in arms), 'arms cover different routes or clips'
what = 'strict driving score' if base['drive'] else 'mean ADE (m)'
print(f'{what}, {len(base["units"])} {"routes" if base["drive"] else "clips"}')
for a in arms:
    per_seed = [mean(a['t'][(s, u)] for u in a['units']) for s in a['seeds']]
    line = f'{a["label"]}: seeds ' + ' '.join(f'{x:.3f}' for x in per_seed) + f', mean {mean(per_seed):.3f}'
    if a is not base:
        lo, hi = interval(a, base, rng)
        line += f'; − {base["label"]}: {diff(a, base, range(3), a["units"]):+.3f} [{lo:+.3f}, {hi:+.3f}]'
    print(line)
if base['drive']:
    kind = {r['route']: r['kind'] for r in base['rows']}
    print('kind\t' + '\t'.join(a['label'] for a in arms))
    for k in sorted(set(kind.values())):
        rk = [u for u in base['units'] if kind[u] == k]
        print(k + '\t' + '\t'.join(f'{mean(a["t"][(s, u)] for s in a["seeds"] for u in rk):.2f}' for a in arms))
    for a in arms:
        f = lambda key: sum(r[key] == 'true' for r in a['rows']) / len(a['rows'])
        print(f'{a["label"]}: at-fault collision {f("at_fault_collision"):.3f}, off-road {f("off_road"):.3f}, '
              f'timeout {f("timeout"):.3f}, route deviation {f("route_deviation"):.3f}')
