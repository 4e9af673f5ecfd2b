#!/usr/bin/env bash
# quovla's CUDA build (`--features cuda`) checked on a machine without a GPU (DESIGN §21).
#
# candle-kernels' build script compiles its .cu kernels with nvcc (to PTX, and the MoE/GGUF
# ones into a static library) even for `cargo check`, and cudarc's runs `nvcc --version` to pick
# the CUDA API it binds; neither needs a GPU, a driver or cuBLAS/cuRAND (those are only linked,
# and `check` does not link). So the toolkit comes from NVIDIA's PyPI wheels
# (tools/cuda_requirements.txt) in a venv kept between runs and rebuilt when that list changes,
# and the environment that points the build at it is set for the cargo command only.
#
#   tools/cuda_check.sh                  # clippy -D warnings of the workspace with cuda
#   tools/cuda_check.sh check -p quovla --features cuda --release   # any cargo command, same env
#   tools/cuda_check.sh --install-only   # just the toolkit (what .ci/run calls)
#
# QUOVLA_CUDA_DIR moves the venv (default /var/tmp/quovla-ci-cuda); CUDA_COMPUTE_CAP overrides the
# pinned compute capability.
set -euo pipefail
cd "$(dirname "$0")/.."

CUDA_DIR="${QUOVLA_CUDA_DIR:-/var/tmp/quovla-ci-cuda}"
REQ=tools/cuda_requirements.txt
REQ_HASH="$(sha256sum "$REQ" | cut -c1-16)"
if [ ! -f "$CUDA_DIR/.req-$REQ_HASH" ]; then
    # Installed beside the target and renamed at the end: a killed install leaves no toolkit
    # that looks complete, and two checks starting at once do not write into one folder.
    STAGE="$CUDA_DIR.tmp-$$"
    rm -rf "$STAGE"
    trap 'rm -rf "$STAGE"' EXIT
    python3 -m venv "$STAGE/pip-venv"
    # --no-deps: the list pins every wheel of the toolkit, so an unpinned dependency of one of
    # them cannot bring in a newer CUDA beside it. --target: a plain folder, no interpreter
    # paths inside, so it can be renamed.
    "$STAGE/pip-venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
        --target "$STAGE/site" -r "$REQ"
    rm -rf "$STAGE/pip-venv"
    touch "$STAGE/.req-$REQ_HASH"
    if [ ! -f "$CUDA_DIR/.req-$REQ_HASH" ]; then
        rm -rf "$CUDA_DIR"
        mv -T "$STAGE" "$CUDA_DIR"
    fi
    rm -rf "$STAGE"
    trap - EXIT
fi

# The CUDA 13 wheels share one toolkit tree; nvcc.profile finds include/, include/cccl and nvvm/
# relative to bin/, so PATH is all nvcc needs. CUDA_HOME/CUDA_PATH are where cudarc's build
# script looks for the libraries it would link against.
CUDA_ROOT="$CUDA_DIR/site/nvidia/cu13"
if [ ! -x "$CUDA_ROOT/bin/nvcc" ]; then
    echo "cuda_check: no nvcc at $CUDA_ROOT/bin/nvcc (the wheels in $REQ changed layout?)" >&2
    exit 1
fi

# Compute capability 9.0: the H100 and H200 that issue 18's GPU benchmark runs on. cudaforge
# turns "90" into sm_90a (Hopper's arch-specific instruction set), so
# both the PTX and the static library's SASS load on sm_90 GPUs only: another generation needs
# its own build (CUDA_COMPUTE_CAP=80 for an A100, 100 for a B200). Pinned because without it
# cudaforge asks nvidia-smi, which a machine without a GPU does not have.
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export PATH="$CUDA_ROOT/bin:$PATH" CUDA_HOME="$CUDA_ROOT" CUDA_PATH="$CUDA_ROOT"

if [ "${1:-}" = --install-only ]; then
    exit 0
fi

if [ "$#" -eq 0 ]; then
    # `make lint` again with the CLI's `cuda` feature, which turns on quovla-train's and so
    # candle-core's for the whole graph: every crate and target on candle compiles against
    # the CUDA backend. The whole workspace rather than the two crates with the feature, so
    # that the features of every other dependency resolve as in `make lint` and its checked
    # crates are reused from the same target dir instead of checked again.
    set -- clippy --workspace --all-targets --features quovla/cuda -- -D warnings
fi
echo "cuda_check: nvcc $("$CUDA_ROOT/bin/nvcc" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p'), compute capability $CUDA_COMPUTE_CAP: cargo $*"
exec "${CARGO:-cargo}" "$@"
