"""quovla's model without the quotient block is π0.5: held against LeRobot 0.4.4's PI05
(tests/pi05/reference.py; the transformers shim in lerobot_shim.py is the only part of the
reference that is ours).

LeRobot builds the model at a reduced size with random weights and writes them as
`PI05Policy.save_pretrained` does (`model.safetensors`, keys under `model.`); quovla loads
them through its LeRobot layout (`quovla forward --weights`), and for the same
observation, noise and τ both give the prefix (embeddings, padding, positions), the velocity
(LeRobot's KV-cache `denoise_step` and its joint training `forward`) and 10-step sampled
actions. The mutation tests show the comparison fails when the reference has a flipped RoPE
sign, swapped adaRMS scale/shift, or Euler steps in the wrong direction.

The quovla binary is $QUOVLA_BIN (default target/debug/quovla); missing, the tests skip, or
fail under CI.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import reference  # noqa: E402

TOL = 1e-4


def _ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false")


def _quovla() -> Path:
    raw = Path(os.environ.get("QUOVLA_BIN", "target/debug/quovla"))
    path = raw if raw.is_absolute() else REPO / raw
    if not (path.is_file() and os.access(path, os.X_OK)):
        msg = f"quovla binary not found at {path} (set QUOVLA_BIN or build it: cargo build -p quovla)"
        if _ci():
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pi05")
    written = reference.write_case(folder)
    proc = subprocess.run(
        [str(_quovla()), "forward", "--model", str(folder / "model.json"), "--weights", str(folder / "weights"),
         "--inputs", str(folder / "inputs.safetensors"), "--output", str(folder / "quovla.safetensors"),
         "--steps", str(reference.STEPS)],
        capture_output=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    assert b"0 fresh" in proc.stderr, "every parameter comes from LeRobot's file"
    return {**written, "quovla": load_file(str(folder / "quovla.safetensors"))}


def differences(quovla: dict, ref: dict) -> dict:
    """Max abs difference per compared quantity (prefix numbers over real tokens only: what
    padded tokens hold is masked out of every attention, and the two pick different
    don't-care values there)."""
    valid = ref["prefix.valid"]
    out = {
        "prefix.valid": 0.0 if torch.equal(quovla["prefix.valid"].bool(), valid) else float("inf"),
        "prefix.positions": float((quovla["prefix.positions"][valid] - ref["prefix.positions"][valid]).abs().max()),
        "prefix.embeddings": float((quovla["prefix.embeddings"] - ref["prefix.embeddings"])[valid].abs().max()),
        "v_cached": float((quovla["v_raw"] - ref["v_cached"]).abs().max()),
        "v_joint": float((quovla["v_raw"] - ref["v_joint"]).abs().max()),
        "actions": float((quovla["actions"] - ref["actions"]).abs().max()),
    }
    return out


def test_lerobot_paths_agree_with_each_other(case):
    ref = reference.outputs(case["model"], case["inputs"])
    assert float((ref["v_cached"] - ref["v_joint"]).abs().max()) <= TOL
    assert float(ref["v_cached"].abs().max()) > 0.5, "a velocity of substance, not near 0"
    assert float((ref["actions"] - case["inputs"].noise).abs().max()) > 0.5, "sampling moved"


def test_quovla_is_lerobots_pi05(case):
    ref = reference.outputs(case["model"], case["inputs"])
    diff = differences(case["quovla"], ref)
    assert diff["prefix.valid"] == 0.0
    assert diff["prefix.positions"] == 0.0
    bad = {k: v for k, v in diff.items() if v > TOL}
    assert not bad, f"beyond {TOL}: {bad} (all: {diff})"
    # Without the quotient block the quantized route is the raw one.
    assert torch.equal(case["quovla"]["v_quantized"], case["quovla"]["v_raw"])


@pytest.mark.parametrize("mutation", sorted(reference.MUTATIONS))
def test_the_comparison_catches_a_mutated_reference(case, mutation, monkeypatch):
    apply, caught_by = reference.MUTATIONS[mutation]
    apply(monkeypatch)
    ref = reference.outputs(case["model"], case["inputs"])
    diff = differences(case["quovla"], ref)
    for key in caught_by:
        assert diff[key] > 100 * TOL, f"{mutation}: {key} differs by only {diff[key]} ({diff})"
