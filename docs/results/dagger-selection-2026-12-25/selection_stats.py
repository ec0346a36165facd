"""Which round `best/` should be: chosen on the runs' own 18 validation routes, on 54 other
validation routes (route seed 1), or the final round, each scored on the 108 validation routes of
route seed 0.

Inputs: per_route_seed1_54.csv (every round k of every run on the 54 routes, drivers RUN_kK),
per_route_seed0_108.csv (the picked intermediate rounds on the 108 routes), the camera page's
per_route.csv (each run's BC, k = 0, as bc_SIZE_s0, and its final round, k = 3, as RUN) and
val18_by_round.json (each run's strict score on its 18 selection routes after rounds 0-3, from
its metrics.jsonl). Prints each run's picks and their scores on the 108, the mean of each rule, and
the mean paired difference of each rule to the 18-route pick (95% bootstrap over runs and routes
together, 4,000 resamples).
Usage: python3 selection_stats.py   (in this folder)
"""
import csv, json, random, statistics
mean = statistics.mean


def scores(path):
    out = {}
    for r in csv.DictReader(open(path)):
        out.setdefault(r['driver'], {})[int(r['route'])] = float(r['driving_score'])
    return out


s54, s108, cam = scores('per_route_seed1_54.csv'), scores('per_route_seed0_108.csv'), \
    scores('../camera-128-2026-12-25/per_route.csv')
val18 = json.load(open('val18_by_round.json'))
routes = sorted(cam['bc_64_s0'])


def on108(run, k):
    size = run.split('_')[1]
    if k == 0:
        return cam[f'bc_{size}_s0']
    return cam[run] if k == 3 else s108[f'{run}_k{k}']


picks = {}
for run, v18 in val18.items():
    v54 = [mean(s54[f'{run}_k{k}'].values()) for k in range(4)]
    p18, p54 = v18.index(max(v18)), v54.index(max(v54))
    picks[run] = {'18 routes': p18, '54 other routes': p54, 'final round': 3}
    print(run, 'on 18:', [round(x, 3) for x in v18], 'pick', p18, '| on 54:', [round(x, 3) for x in v54], 'pick', p54,
          '| on 108, picks 18/54/final:', [round(mean(on108(run, k).values()), 3) for k in (p18, p54, 3)])
rules = ['18 routes', '54 other routes', 'final round']
for rule in rules:
    print(f'{rule}: mean on 108 = {mean(mean(on108(r, p[rule]).values()) for r, p in picks.items()):.3f}')
rng = random.Random(0)
runs = list(picks)


def diff(rule, rs, rr):
    return mean(on108(r, picks[r][rule])[x] - on108(r, picks[r]['18 routes'])[x] for r in rs for x in rr)


for rule in rules[1:]:
    bs = sorted(diff(rule, [rng.choice(runs) for _ in runs], [rng.choice(routes) for _ in routes]) for _ in range(4000))
    print(f'{rule} − 18 routes: {diff(rule, runs, routes):+.3f} [{bs[100]:+.3f}, {bs[3899]:+.3f}]')
