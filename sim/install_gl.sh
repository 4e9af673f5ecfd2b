#!/usr/bin/env bash
# MuJoCo's headless rendering on the CPU: Mesa's EGL (llvmpipe), with OSMesa as the fallback
# (MUJOCO_GL=osmesa). Installs the Debian packages only where a library is missing.
set -euo pipefail
need=()
for pkg in libegl1 libgl1 libglx-mesa0 libgl1-mesa-dri libosmesa6; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
[ ${#need[@]} -eq 0 ] && exit 0
echo "installing ${need[*]}"
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
