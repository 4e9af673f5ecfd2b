"""Writes the first N camera JPEGs of a log as files: dump_jpegs.py LOG OUTDIR [N]."""
import sys
from pathlib import Path

from rosbags.highlevel import AnyReader

log, out, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 200
out.mkdir(parents=True, exist_ok=True)
with AnyReader([log]) as r:
    conns = [c for c in r.connections if c.msgtype.endswith("CompressedImage")]
    for i, (conn, _t, raw) in enumerate(r.messages(connections=conns)):
        if i >= n:
            break
        (out / f"{i:04d}.jpg").write_bytes(r.deserialize(raw, conn.msgtype).data.tobytes())

# The same three steps with Pillow (libjpeg-turbo), as bench/py_convert.py runs them, for comparison.
import io  # noqa: E402
import time  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from py_convert import resize_with_pad  # noqa: E402
from PIL import Image  # noqa: E402

data = [p.read_bytes() for p in sorted(out.glob("*.jpg"))]
t0 = time.perf_counter()
dec = [Image.open(io.BytesIO(b)).convert("RGB") for b in data]
t1 = time.perf_counter()
rs = [resize_with_pad(d, 224, 224) for d in dec]
t2 = time.perf_counter()
for x in rs:
    x.save(io.BytesIO(), format="JPEG", quality=90)
t3 = time.perf_counter()
k = 1e3 / len(data)
print(f"{len(data)} JPEGs in {out}; Pillow per image: decode {(t1 - t0) * k:.2f} ms, resize_with_pad "
      f"{(t2 - t1) * k:.2f} ms, JPEG q90 encode {(t3 - t2) * k:.2f} ms")
