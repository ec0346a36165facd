#!/usr/bin/env python3
"""Averages the F32 tensors of several checkpoints' model.safetensors (numpy only; other files copied from
the first). Usage: scripts/average_checkpoints.py OUT_DIR CKPT_DIR...  (docs/results/bc-robustness-2026-12-13.md)"""
import json, struct, sys, os, shutil
import numpy as np
def read(p):
    b = open(p, 'rb').read(); n = struct.unpack('<Q', b[:8])[0]; h = json.loads(b[8:8+n]); return h, b[8+n:]
out, dirs = sys.argv[1], sys.argv[2:]
os.makedirs(out, exist_ok=True)
for f in os.listdir(dirs[0]):
    if f != 'model.safetensors': shutil.copy(os.path.join(dirs[0], f), out)
hs = [read(os.path.join(d, 'model.safetensors')) for d in dirs]
h0, d0 = hs[0]; meta = {k: v for k, v in h0.items() if k == '__metadata__'}
tensors = {}
for k, v in h0.items():
    if k == '__metadata__': continue
    s, e = v['data_offsets']
    if v['dtype'] == 'F32':
        acc = sum(np.frombuffer(d[s:e], dtype='<f4').astype(np.float64) for h, d in hs) / len(hs)
        tensors[k] = (v, acc.astype('<f4').tobytes())
    else: tensors[k] = (v, d0[s:e])
hdr = dict(meta); off = 0; blobs = []
for k, (v, b) in tensors.items():
    hdr[k] = {'dtype': v['dtype'], 'shape': v['shape'], 'data_offsets': [off, off + len(b)]}; off += len(b); blobs.append(b)
hb = json.dumps(hdr).encode(); hb += b' ' * ((8 - len(hb) % 8) % 8)
with open(os.path.join(out, 'model.safetensors'), 'wb') as f:
    f.write(struct.pack('<Q', len(hb))); f.write(hb); [f.write(b) for b in blobs]
print('averaged', len(dirs), '->', out)
