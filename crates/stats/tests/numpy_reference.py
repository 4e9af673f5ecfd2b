"""Reference statistics for quovla-stats, computed by numpy (and exact integer arithmetic).

Usage: numpy_reference.py OUT_DIR

Writes, per case, OUT_DIR/<name>.f32 (raw little-endian float32, rows x dims, row-major)
and one OUT_DIR/cases.json describing every case and what the Rust side must produce:

- quantiles q01..q99: numpy.quantile(x.astype(float64), q, axis=0), default "linear";
- min / max: numpy in float64;
- mean / std (population): numpy in float64, and the exact values correctly rounded
  (from exact integer sums, independent of numpy's summation order);
- for cases with NaN/Inf: the (row, dim) of the first bad value in row-major order.

Every float is written as the integer of its IEEE-754 bits, so nothing is lost in JSON.
"""

import json
import math
import struct
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

QUANTILES = [0.01, 0.10, 0.50, 0.90, 0.99]


def bits(v):
    return struct.unpack("<Q", struct.pack("<d", float(v)))[0]


def exact_sums(col):
    """Exact sum and sum of squares of a float32 column, as Python ints in units of
    2^-149 and 2^-298."""
    u = col.view(np.uint32).astype(np.int64)
    e = (u >> 23) & 0xFF
    m = (u & 0x7FFFFF) | ((e != 0).astype(np.int64) << 23)
    signed = np.where((u >> 31) != 0, -m, m)
    s = 0
    q = 0
    for ev in np.unique(e):
        sel = e == ev
        shift = max(int(ev), 1) - 1
        # |sum| < 2^24 * n: exact in int64 for any n used here.
        s += int(signed[sel].sum()) << shift
        # m^2 < 2^48 would overflow int64 when summed, so split m = hi * 2^12 + lo.
        ms = m[sel]
        hi = ms >> 12
        lo = ms & 0xFFF
        sq = (int((hi * hi).sum()) << 24) + (int((hi * lo).sum()) << 13) + int((lo * lo).sum())
        q += sq << (2 * shift)
    return s, q


def exact_mean_std(col):
    n = len(col)
    s, q = exact_sums(col)
    if s == 0:
        mean = -0.0 if np.all(np.signbit(col)) and np.all(col == 0) else 0.0
    else:
        mean = float(Fraction(s, n << 149))
    r = n * q - s * s
    assert r >= 0
    if r == 0:
        return mean, 0.0
    # std = sqrt(r) / n * 2^-149. Scale so the integer part has >= 64 bits; a non-exact
    # remainder is replaced by half a unit, which rounds the same way (see the Rust side).
    k = max(0, 66 + n.bit_length() - r.bit_length() // 2)
    big = r << (2 * k)
    root = math.isqrt(big)
    t, rem = divmod(root, n)
    sticky = 1 if (root * root != big or rem != 0) else 0
    std = float(Fraction(2 * t + sticky, 1 << (150 + k)))
    return mean, std


def f32(a):
    a = np.asarray(a, dtype=np.float64)
    # Heavy-tailed draws can exceed float32's range; keep the data finite.
    lim = float(np.finfo(np.float32).max)
    return np.clip(a, -lim, lim).astype(np.float32)


def cases(rng):
    n = 20_000
    yield "heavy_tails", np.stack(
        [f32(rng.standard_cauchy(n)), f32(rng.pareto(1.2, n)), f32(-rng.pareto(0.8, n) * 1e3)], 1
    )
    yield "duplicates", np.stack(
        [
            f32(rng.choice([-1.5, 0.0, 0.25, 3.0, 7.0], 50_000)),
            f32(rng.choice([2.0, 2.0, 2.0, 9.0, -4.0], 50_000)),
        ],
        1,
    )
    yield "constant", np.stack([f32(rng.normal(size=1000)), f32(np.full(1000, 0.7)), f32(rng.uniform(size=1000))], 1)
    mix = np.where(rng.uniform(size=30_000) < 0.3, rng.normal(-5, 0.1, 30_000), rng.normal(5, 0.1, 30_000))
    yield "bimodal", np.stack([f32(mix), f32(-mix * 100)], 1)
    yield "magnitudes", np.stack(
        [
            f32(rng.normal(size=10_000) * 1e-30),
            f32(rng.normal(size=10_000) * 1e30),
            f32(rng.choice([-3.3e38, 3.3e38, 1.0, -1e-38], 10_000)),
            f32(rng.normal(size=10_000) * 1e-38),
        ],
        1,
    )
    zeros = f32(rng.choice([-0.0, 0.0, 1.0, -2.0], 1000))
    yield "signed_zero", np.stack([zeros, f32(np.full(1000, -0.0)), f32(np.zeros(1000))], 1)
    sub = rng.integers(1, 0x7FFFFF, size=5000, dtype=np.uint32) | (rng.integers(0, 2, 5000, dtype=np.uint32) << 31)
    yield "subnormals", np.stack([sub.view(np.float32), f32(rng.normal(size=5000) * 1e-40)], 1)
    # Robot-like: 7 joint angles over 40 episodes of 250 frames, plus a binary gripper.
    t = np.arange(40 * 250) / 10.0
    joints = [f32(np.sin(t * (0.3 + 0.1 * j) + j) * (1 + 0.1 * j) + rng.normal(0, 0.01, t.size)) for j in range(7)]
    gripper = f32((np.sin(t * 0.7) > 0).astype(np.float64))
    yield "robot", np.stack(joints + [gripper], 1)
    rows = 2_500_000  # x 4 dims = 10 M values, 40 MB
    yield "large", np.stack(
        [
            f32(rng.normal(size=rows)),
            f32(rng.uniform(-3, 3, rows)),
            f32(rng.integers(0, 7, rows) * 0.125),
            f32(rng.exponential(2.0, rows)),
        ],
        1,
    )
    yield "n1", f32([[1.25, -0.0, 3e-42, -7.5, 1e38]])
    yield "n2", f32([[1.0, -5.0, 0.1], [2.0, 5.0, 0.1]])


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20240611)
    described = []
    for name, x in cases(rng):
        x = np.ascontiguousarray(x, dtype=np.float32)
        assert np.all(np.isfinite(x)), name
        (out / f"{name}.f32").write_bytes(x.astype("<f4").tobytes())
        x64 = x.astype(np.float64)
        qs = np.quantile(x64, QUANTILES, axis=0)
        dims = []
        for d in range(x.shape[1]):
            col = x[:, d]
            mean, std = exact_mean_std(col)
            has_pos = np.any((col == 0) & ~np.signbit(col))
            has_neg = np.any((col == 0) & np.signbit(col))
            dims.append(
                {
                    "min": bits(x64[:, d].min()),
                    "max": bits(x64[:, d].max()),
                    "quantiles": [bits(qs[i, d]) for i in range(len(QUANTILES))],
                    "mean_exact": bits(mean),
                    "std_exact": bits(std),
                    "mean_numpy": bits(np.mean(x64[:, d])),
                    "std_numpy": bits(np.std(x64[:, d])),
                    "abs_scale": bits(np.mean(np.abs(x64[:, d]))),
                    "rms_scale": bits(math.sqrt(np.mean(x64[:, d] ** 2))),
                    # numpy's partition may order -0.0 and +0.0 either way.
                    "signed_zero_ambiguous": bool(has_pos and has_neg),
                }
            )
        described.append({"name": name, "rows": x.shape[0], "dims": x.shape[1], "expect": dims})
    # Cases that must be refused: the first non-finite value in row-major order.
    for name, bad, row, dim in [("nan", np.nan, 37, 2), ("inf", -np.inf, 5, 0)]:
        x = f32(rng.normal(size=(100, 3)))
        x[row, dim] = bad
        x[row + 10, 1] = np.nan
        (out / f"{name}.f32").write_bytes(x.astype("<f4").tobytes())
        described.append({"name": name, "rows": 100, "dims": 3, "error": {"row": row, "dim": dim}})
    (out / "cases.json").write_text(json.dumps(described))


if __name__ == "__main__":
    main()
