"""Open-loop ADE of two BC recipes over training seeds, from one per-clip CSV per seed (`pidrive
eval`'s per_clip.csv rows of models A and B). Prints each seed's means and the mean paired
difference B − A with a 95% bootstrap resampling seeds and clips together, overall and on bends.
Usage: python3 ade_stats.py A B eval-val-seed0.csv [...]
"""
import csv, random, statistics, sys
a_name, b_name, paths = sys.argv[1], sys.argv[2], sys.argv[3:]
runs = []
for p in paths:
    rows = list(csv.DictReader(open(p)))
    runs.append({(r['model'], r['clip_id']): r for r in rows})
clips = sorted({c for m, c in runs[0] if m == a_name})
rng = random.Random(0)
ade = lambda run, m, c: float(run[(m, c)]['ade'])
for name, keep in (('all', lambda c: True), ('bend', lambda c: runs[0][(a_name, c)]['scenario'] == 'bend')):
    cs = [c for c in clips if keep(c)]
    for p, run in zip(paths, runs):
        print(f'{name} {p}: {a_name} {statistics.mean(ade(run, a_name, c) for c in cs):.2f}  '
              f'{b_name} {statistics.mean(ade(run, b_name, c) for c in cs):.2f} m')
    m = statistics.mean(ade(k, b_name, c) - ade(k, a_name, c) for k in runs for c in cs)
    stats = []
    for _ in range(4000):
        pick = [rng.choice(runs) for _ in runs]
        cc = [rng.choice(cs) for _ in cs]
        stats.append(statistics.mean(ade(k, b_name, c) - ade(k, a_name, c) for k in pick for c in cc))
    stats.sort()
    print(f'{name}: {b_name} − {a_name} over {len(runs)} seeds, {len(cs)} clips: {m:+.2f} m '
          f'[{stats[100]:+.2f}, {stats[3899]:+.2f}]')
