"""Each run's validation evaluations and per-step update statistics, from metrics.jsonl files."""
import json, sys
for f in sys.argv[1:]:
  print('==',f)
  for l in open(f):
    d=json.loads(l)
    if 'eval/driving_score' in d: print('EVAL',d['step'],round(d['eval/driving_score'],3),'col',round(d['eval/collision'],2),'off',round(d['eval/off_road'],2),'dev',round(d['eval/route_deviation'],2))
    else: print(d['step'],'trunk',round(d.get('cl/trunk_driving_score',-1),3),'R',round(d['reward/total'],3),'gstd',round(d['reward/group_std'],3),'clip',round(d['grpo/clip_frac'],3),'kl',round(d['grpo/kl'],4),'tr',d['cl/decisions_trained'],'gn',round(d['train/grad_norm'],2))
