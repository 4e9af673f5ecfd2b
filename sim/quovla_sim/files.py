"""Files that are complete or absent: written beside their place, flushed, renamed."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_json(path: Path, value) -> None:
    """`path` complete or not at all: written beside, flushed to disk, renamed."""
    tmp = path.with_name(path.name + ".part")
    with tmp.open("w") as f:
        f.write(json.dumps(value, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
