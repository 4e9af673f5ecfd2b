#!/usr/bin/env bash
# Rebuilds crates/report/fonts/DejaVuSans-subset.ttf, the font of `quovla report`'s plots
# (crates/report/fonts/LICENSE): DejaVu Sans from Debian's fonts-dejavu-core, cut to printable
# ASCII, Latin-1 and the few symbols the plots print (– — … − ≤ ≥ ≈ µ ×), without hinting or
# layout features (≈ 27 KB instead of 740 KB). Needs fontTools (`pip install fonttools`).
set -euo pipefail
cd "$(dirname "$0")/.."
src="${1:-/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf}"
pyftsubset "$src" \
    --unicodes="U+0020-007E,U+00A0-00FF,U+2013,U+2014,U+2026,U+2212,U+2264,U+2265,U+00B5,U+00D7,U+2248" \
    --layout-features='' --no-hinting --desubroutinize \
    --output-file=crates/report/fonts/DejaVuSans-subset.ttf
