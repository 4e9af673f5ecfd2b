#!/usr/bin/env bash
# Downloads the wheels of bench/gpu/wheels.txt — what bench/gpu/lerobot_pi05_steps.py imports
# that the GPU machine's image (Python 3.12, torch 2.11, transformers 5.x) lacks or has at an
# incompatible version — into bench/gpu/wheels/, for Python 3.12 on manylinux x86_64. No
# dependencies are resolved (--no-deps): wheels.txt is the complete list. The wheels are
# fetched into a folder beside the target and renamed over it at the end, so an interrupted
# run leaves the previous set in place.
#
# On the GPU machine (no network):
#   python -m pip install --no-index --no-deps --target /tmp/site bench/gpu/wheels/*.whl
#   PYTHONPATH=/tmp/site python bench/gpu/lerobot_pi05_steps.py --device cuda
set -euo pipefail
cd "$(dirname "$0")/../.."
list=bench/gpu/wheels.txt
dest=bench/gpu/wheels
stage=$(mktemp -d "$dest.partial.XXXXXX")
trap 'rm -rf "$stage"' EXIT

mapfile -t reqs < <(grep -Ev '^[[:space:]]*(#|$)' "$list")
for req in "${reqs[@]}"; do
    [[ $req =~ ^[A-Za-z0-9._-]+==[A-Za-z0-9.+!_-]+$ ]] || { echo "$list: not NAME==VERSION: $req" >&2; exit 1; }
done
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --disable-pip-version-check -d "$stage" "${reqs[@]}"

got=$(find "$stage" -maxdepth 1 -name '*.whl' | wc -l)
if [[ $got -ne ${#reqs[@]} ]]; then
    echo "expected ${#reqs[@]} wheels, got $got in $stage" >&2
    exit 1
fi
rm -rf "$dest.old"
[[ -d $dest ]] && mv "$dest" "$dest.old"
mv "$stage" "$dest"
rm -rf "$dest.old"
trap - EXIT
ls -l "$dest"
du -b "$dest"/*.whl | awk '{s += $1} END {printf "%d wheels, %.1f MB (%d bytes)\n", NR, s / 1e6, s}'
