#!/usr/bin/env bash
# Installs headless OpenGL for MuJoCo rendering (`uspc-worker --record-video`, the video tests
# in clients/python/tests/test_video.py) when it is missing: EGL (libegl1 + Mesa's EGL and its
# software driver, llvmpipe, so no GPU is needed) and OSMesa, the fallback. The worker probes
# MUJOCO_GL=egl, then osmesa. PyOpenGL, which mujoco's egl and osmesa back ends use, comes with
# mujoco (pinned by the package's `video` extra). Idempotent; python.sh runs it before the tests.
set -euo pipefail

PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
missing=()
for p in "${PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
    echo "gl.sh: headless GL already installed (${PKGS[*]})"
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO="sudo"
    else
        echo "gl.sh: not root and no sudo; cannot install ${missing[*]} (apt-get install ${missing[*]})" >&2
        exit 1
    fi
fi

export DEBIAN_FRONTEND=noninteractive
echo "gl.sh: installing ${missing[*]}"
# Wait for another apt (chromium.sh) rather than fail on its lock; update the lists only when
# the install needs it (chromium.sh has usually just done so).
APT=($SUDO apt-get -o DPkg::Lock::Timeout=600 -y -q --no-install-recommends)
if ! "${APT[@]}" install "${missing[@]}"; then
    $SUDO apt-get -o DPkg::Lock::Timeout=600 update -q
    "${APT[@]}" install "${missing[@]}"
fi
