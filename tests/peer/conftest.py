"""Shared pieces of the peer tests: finding and running the quovla binary.

The binary is $QUOVLA_BIN, default target/debug/quovla under the repository
root (a relative $QUOVLA_BIN is taken relative to the repository root too).
When it does not exist the tests that need it skip, except under CI (env CI
set and not "0"/"false"), where they fail: CI must have built it.

Every test first does its Python half (write a log, read it back with the peer,
check the peer sees what was written) and only then asks for the binary, so
`QUOVLA_BIN=/nonexistent pytest tests/peer` still exercises the writers and
peers and skips only the quovla comparisons.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import peerlib  # noqa: E402


def _bin_path() -> Path:
    raw = os.environ.get("QUOVLA_BIN", "target/debug/quovla")
    p = Path(raw)
    return p if p.is_absolute() else REPO / p


def _strict_json(text: str, what: str):
    def bad_constant(name):
        raise ValueError(f"{what}: {name} is not valid JSON")

    return json.loads(text, parse_constant=bad_constant)


class Quovla:
    """Runs the binary; skips (or fails under CI) when it is missing."""

    def __init__(self) -> None:
        self.path = _bin_path()

    def require(self) -> None:
        if self.path.is_file() and os.access(self.path, os.X_OK):
            return
        msg = (
            f"quovla binary not found at {self.path} (set QUOVLA_BIN, or build it: cargo build -p quovla)"
        )
        if peerlib.env_flag("CI"):
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)

    def run(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        self.require()
        cmd = [str(self.path), *args]
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout, check=False)
        if proc.returncode != 0:
            err = proc.stderr.decode(errors="replace")[-4000:]
            out = proc.stdout.decode(errors="replace")[-2000:]
            pytest.fail(f"`{' '.join(cmd)}` exited {proc.returncode}\nstderr:\n{err}\nstdout (tail):\n{out}",
                        pytrace=False)
        return proc

    def inspect(self, path: Path) -> dict:
        proc = self.run("inspect", str(path), "--json")
        text = proc.stdout.decode()
        try:
            return _strict_json(text, "inspect --json")
        except ValueError as err:
            pytest.fail(f"`quovla inspect {path} --json` printed no single JSON object: {err}\n{text[:2000]}",
                        pytrace=False)

    def cat(self, path: Path, topics: list[str] = ()) -> list[dict]:
        args = ["cat", str(path)]
        for t in topics:
            args += ["--topic", t]
        args.append("--json")
        proc = self.run(*args)
        lines = []
        for k, line in enumerate(proc.stdout.decode().splitlines()):
            if not line.strip():
                continue
            try:
                obj = _strict_json(line, f"cat line {k + 1}")
            except ValueError as err:
                pytest.fail(f"`quovla {' '.join(args)}`: line {k + 1} is not JSON: {err}\n{line[:500]}",
                            pytrace=False)
            if not isinstance(obj, dict):
                pytest.fail(f"`quovla {' '.join(args)}`: line {k + 1} is not a JSON object: {line[:200]}",
                            pytrace=False)
            lines.append(obj)
        return lines


@pytest.fixture(scope="session")
def quovla() -> Quovla:
    return Quovla()


@pytest.fixture(scope="session")
def peer_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("peer_logs")
