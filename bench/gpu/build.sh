#!/usr/bin/env bash
# Builds bench/gpu/bin/quovla: the release binary with `--features cuda` for compute capability
# 9.0 (H100/H200), made on this machine without a GPU for bench/gpu/run.sh on one that has no
# Rust toolchain (DESIGN §21).
#
# The CUDA compiler and headers come from tools/cuda_check.sh's wheels (the same toolkit CI lints
# the cuda build with). cudarc links the driver (libcuda), cuBLAS, cuBLASLt, cuRAND and NVRTC by
# name (candle's `dynamic-linking`); none of them is needed to build, only their names: the link
# is made against stub libraries generated here, one per library, with the real library's
# soname and every function cudarc declares for it, and the GPU machine's loader binds the real
# ones (its driver, and its PyTorch's nvidia-* wheels, which run.sh puts on LD_LIBRARY_PATH).
#
#   bash bench/gpu/build.sh
#
# Environment: QUOVLA_GPU_TARGET (the cargo target dir, default /var/tmp/quovla-gpu-target: a
# separate one, the link flags differ), CUDA_COMPUTE_CAP (90).
set -euo pipefail
cd "$(dirname "$0")/../.."

target=${QUOVLA_GPU_TARGET:-/var/tmp/quovla-gpu-target}
stubs=$target/cuda-stubs
mkdir -p "$stubs" bench/gpu/bin

cudarc=$(cargo metadata --format-version 1 --features quovla/cuda 2>/dev/null |
    python3 -c 'import json, sys
pkgs = json.load(sys.stdin)["packages"]
print(next(p["manifest_path"] for p in pkgs if p["name"] == "cudarc").rsplit("/", 1)[0])')

# library (cudarc's module) → soname of CUDA 13's library.
for pair in driver:libcuda.so.1 cublas:libcublas.so.13 cublaslt:libcublasLt.so.13 \
    curand:libcurand.so.10 nvrtc:libnvrtc.so.13; do
    module=${pair%%:*}
    soname=${pair#*:}
    link_name=${soname%%.so*}
    # Every function cudarc's bindings name for the library (its loader strings).
    grep -ho 'load::<_F>("[A-Za-z0-9_]*")' "$cudarc/src/$module/sys/mod.rs" |
        sed 's/.*("\(.*\)")/\1/' | sort -u |
        awk '{print "void " $1 "(void) {}"}' >"$stubs/$module.c"
    [ -s "$stubs/$module.c" ] || { echo "build.sh: no functions found for $module in $cudarc" >&2; exit 1; }
    gcc -shared -fPIC -Wl,-soname,"$soname" -o "$stubs/$link_name.so" "$stubs/$module.c"
done

export CARGO_TARGET_DIR=$target
export RUSTFLAGS="-L native=$stubs"
tools/cuda_check.sh build --release -p quovla --features cuda
install -m 755 "$target/release/quovla" bench/gpu/bin/quovla
# What the GPU machine's loader has to find.
readelf -d bench/gpu/bin/quovla | grep NEEDED
ls -la bench/gpu/bin/quovla
