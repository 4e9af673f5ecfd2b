"""`quovla objective` against an independent numpy reading of DESIGN §6.

The safetensors files are written and read here with plain struct/json/numpy
(the format is an 8-byte header length, a JSON header, raw little-endian
data), so nothing of quovla's is on the Python side.
"""

from __future__ import annotations

import json
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest


def write_safetensors(path: Path, tensors: dict[str, np.ndarray]) -> None:
    header, blobs, offset = {}, [], 0
    for name, arr in tensors.items():
        data = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + b"".join(blobs))


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    buf = path.read_bytes()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8 : 8 + n])
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        assert meta["dtype"] == "F32"
        a, b = meta["data_offsets"]
        out[name] = np.frombuffer(buf[8 + n + a : 8 + n + b], dtype="<f4").reshape(meta["shape"])
    return out


def quantize(z: np.ndarray, bits: int) -> np.ndarray:
    qmax = 2 ** (bits - 1) - 1
    s = np.abs(z).max(axis=-1, keepdims=True) / qmax
    safe = np.where(s > 0, s, 1.0)
    # Half away from zero, as Rust's f32::round (numpy's round is half to even).
    r = np.sign(z / safe) * np.floor(np.abs(z / safe) + 0.5)
    return s * np.clip(r, -qmax, qmax)


def normalize(v: np.ndarray) -> np.ndarray:
    mean = v.mean(axis=1, keepdims=True)
    std = v.std(axis=1, keepdims=True)  # population std
    return (v - mean) / (std + 1e-6)


def complexity(v: np.ndarray, l1: float, l2: float) -> np.ndarray:
    _, t, d = v.shape
    d1 = np.diff(v, axis=1)
    d2 = np.diff(v, n=2, axis=1)
    return l1 * (d1**2).sum(axis=(1, 2)) / ((t - 1) * d) + l2 * (d2**2).sum(axis=(1, 2)) / ((t - 2) * d)


@pytest.mark.parametrize("bits,alpha,g_min,l1,l2", [(8, 0.0, 0.1, 1.0, 1.0), (4, 1.3, 0.25, 0.5, 2.0), (16, -2.0, 0.0, 1.0, 0.0)])
def test_objective_matches_numpy(quovla, tmp_path, bits, alpha, g_min, l1, l2):
    rng = np.random.default_rng(bits)
    h_att = rng.normal(size=(2, 5, 16)).astype(np.float32)
    h_att[1, 2] = 0.0  # an all-zero token quantizes to zero
    grad_out = rng.normal(size=(2, 5, 16)).astype(np.float32)
    t = np.linspace(0, 1, 12)[None, :, None]
    v_q = (np.sin(7 * t + rng.normal(size=(3, 1, 4))) + 0.3 * rng.normal(size=(3, 12, 4))).astype(np.float32)
    v_r = np.sin(3 * t + rng.normal(size=(3, 1, 4))).astype(np.float32)
    u = rng.normal(size=(3, 12, 4)).astype(np.float32)
    inp, out = tmp_path / "in.safetensors", tmp_path / "out.safetensors"
    write_safetensors(inp, {"h_att": h_att, "grad_out": grad_out, "v_q": v_q, "v_r": v_r, "u": u})

    quovla.require()
    r = quovla.run("objective", "--input", str(inp), "--output", str(out), "--bits", str(bits), "--alpha", str(alpha),
                   "--g-min", str(g_min), "--lambda1", str(l1), "--lambda2", str(l2), "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)

    g = g_min + (1 - g_min) / (1 + np.exp(-alpha))
    cq = complexity(normalize(v_q.astype(np.float64)), l1, l2)
    cr = complexity(normalize(v_r.astype(np.float64)), l1, l2)
    want = {"gate": g, "l_q": ((v_q.astype(np.float64) - u) ** 2).mean(), "c_q": cq.mean(), "c_r": cr.mean(),
            "l_tc": np.maximum(cq - cr, 0).mean()}
    assert set(got) == set(want)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-4, abs=1e-6), k
    assert want["l_tc"] > 0  # the hinge is active on this data

    written = read_safetensors(out)
    np.testing.assert_allclose(written["h_hat"], quantize(h_att.astype(np.float64), bits), rtol=1e-5, atol=1e-6)
    assert np.all(written["h_hat"][1, 2] == 0)
    np.testing.assert_allclose(written["grad_h_att"], g * grad_out, rtol=1e-6, atol=1e-7)


def test_objective_rejects_bad_input(quovla, tmp_path):
    inp = tmp_path / "in.safetensors"
    write_safetensors(inp, {"h_att": np.zeros((1, 2, 3), np.float32), "grad_out": np.zeros((1, 2, 3), np.float32)})
    quovla.require()

    def run(*args: str) -> subprocess.CompletedProcess:
        # quovla.run() fails the test on a non-zero exit; here exit 1 is the expectation.
        return subprocess.run([str(quovla.path), *args], capture_output=True, text=True, timeout=60, check=False)

    r = run("objective", "--input", str(inp), "--output", str(tmp_path / "o.safetensors"))
    assert r.returncode == 1
    assert "v_q" in r.stderr
    assert not (tmp_path / "o.safetensors").exists()
    inp.write_bytes(b"garbage")
    r = run("objective", "--input", str(inp), "--output", str(tmp_path / "o.safetensors"))
    assert r.returncode == 1
    assert not (tmp_path / "o.safetensors").exists()
