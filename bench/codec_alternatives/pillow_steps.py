#!/usr/bin/env python3
"""Per-image CPU cost of Pillow's steps in bench/py_convert.py (decode, BILINEAR resize, JPEG q90
encode), on a folder of JPEGs from dump_jpegs.py:
    .venv/bin/python bench/codec_alternatives/pillow_steps.py bench/out/jpegs
"""
import io, sys, time, glob
from PIL import Image
files = sorted(glob.glob(sys.argv[1] + "/*"))[:200]
data = [open(f, "rb").read() for f in files]
def t(f):
    c = time.process_time(); r = f(); return r, (time.process_time() - c) * 1e3 / len(data)
imgs, d = t(lambda: [Image.open(io.BytesIO(b)).convert("RGB") for b in data])
for im in imgs: im.load()
rs, r = t(lambda: [im.resize((224, 168), resample=Image.BILINEAR) for im in imgs])
def pad(x):
    o = Image.new("RGB", (224, 224)); o.paste(x, (0, 28)); return o
ps = [pad(x) for x in rs]
def enc():
    out = []
    for p in ps:
        b = io.BytesIO(); p.save(b, format="JPEG", quality=90); out.append(b.getvalue())
    return out
_, e = t(enc)
_, d2 = t(lambda: [Image.open(io.BytesIO(b)).load() for b in data])
print(f"Pillow per image (CPU ms): decode 640x480 {d:.2f} (again {d2:.2f}), resize BILINEAR {r:.2f}, encode q90 224x224 {e:.2f}")
