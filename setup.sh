#!/usr/bin/env bash
# One-shot, idempotent set-up: Python 3.12 venv in .venv, this package installed editable with its test
# extras, FFmpeg for video decoding, and (where no GPU Vulkan driver is present) Mesa's llvmpipe Vulkan
# driver, which SAPIEN/ManiSkill need even for state observations.
#
#   ./setup.sh            # full set-up (re-running is fast once done)
#   PYTHON=python3.12 ./setup.sh
set -euo pipefail
cd "$(dirname "$0")"

VENV=${VENV:-.venv}
STAMP="$VENV/.setup-stamp"
say() { printf '[setup] %s\n' "$*"; }

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else
  echo "setup: '$*' needs root; run it as root or install the package by hand" >&2; return 1; fi; }

# ---------------------------------------------------------------- Python 3.12
find_python() {
  # Python 3.12 exactly: lerobot 0.6 needs >= 3.12 and ManiSkill's mplib pin has no 3.13 wheels.
  if [ -n "${PYTHON:-}" ]; then echo "$PYTHON"; return; fi
  local c p v
  for c in python3.12 python3; do
    if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      command -v "$c"; return
    fi
  done
  if command -v pyenv >/dev/null; then
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12' | sort -V -r); do
      p="$(pyenv root)/versions/$v/bin/python"; [ -x "$p" ] && { echo "$p"; return; }
    done
  fi
  echo "setup: no Python 3.12 found; install one (e.g. 'pyenv install 3.12') or set PYTHON=/path/to/python3.12" >&2
  return 1
}

# ---------------------------------------------------------------- system packages
apt_updated=0
apt_install() {
  command -v apt-get >/dev/null || { echo "setup: no apt-get; install $* by hand" >&2; return 1; }
  [ $apt_updated = 1 ] || { as_root apt-get update -qq; apt_updated=1; }
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

mesa_version() { { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; } | sed -E 's/^[0-9]+://; s/[^0-9.].*//'; }

ensure_vulkan() {
  if command -v nvidia-smi >/dev/null && nvidia-smi >/dev/null 2>&1; then
    say "NVIDIA GPU present: using its Vulkan driver"; return
  fi
  local v; v=$(mesa_version)
  if [ -n "$v" ] && [ "${v%%.*}" -ge 24 ] && dpkg -s libvulkan1 >/dev/null 2>&1; then return; fi
  command -v apt-get >/dev/null || { echo "setup: install Mesa >= 24 Vulkan drivers (llvmpipe) for ManiSkill" >&2; return 1; }
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" = bookworm ]; then
    # Mesa 22 (Debian 12) llvmpipe is rejected by SAPIEN; bookworm-backports has Mesa 25.
    # Add the backports suite beside the machine's own Debian source, same URI.
    if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
      local uri
      uri=$(grep -hs -E '^URIs:' /etc/apt/sources.list.d/*.sources | grep -v security | head -1 | awk '{print $2}')
      [ -n "$uri" ] || uri=$(grep -hs -E '^deb ' /etc/apt/sources.list | grep -v security | head -1 | awk '{print $2}')
      [ -n "$uri" ] || { echo "setup: no Debian apt source found to add bookworm-backports beside" >&2; return 1; }
      say "adding bookworm-backports (same mirror as the existing Debian source) for Mesa >= 24"
      printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        "$uri" | as_root tee /etc/apt/sources.list.d/bookworm-backports.sources >/dev/null
      apt_updated=0
    fi
    say "installing Mesa llvmpipe Vulkan driver from bookworm-backports"
    apt_install -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    say "installing Mesa llvmpipe Vulkan driver"
    apt_install mesa-vulkan-drivers libvulkan1
  fi
}

ensure_ffmpeg() {
  command -v ffmpeg >/dev/null && return
  say "installing FFmpeg (torchcodec video decoding)"
  apt_install ffmpeg
}

ensure_disk() {
  # A first install writes about 7 GiB (torch with its CUDA libraries); refuse before writing anything.
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import torch' 2>/dev/null && return
  local need_gib=${SETUP_MIN_FREE_GIB:-8} dir free_kib
  dir=$(dirname "$(realpath -m "$VENV")")
  while [ ! -d "$dir" ]; do dir=$(dirname "$dir"); done
  free_kib=$(df -Pk "$dir" | awk 'NR == 2 {print $4}')
  if [ "$free_kib" -lt $((need_gib * 1024 * 1024)) ]; then
    echo "setup: only $((free_kib / 1024 / 1024)) GiB free under $dir, the venv needs about $need_gib GiB; free disk space or set VENV=/a/larger/disk/venv" >&2
    return 1
  fi
}

# ---------------------------------------------------------------- main
hash_inputs() { cat pyproject.toml setup.sh | sha256sum | cut -d' ' -f1; }

ensure_vulkan
ensure_ffmpeg

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$(hash_inputs)" ] && "$VENV/bin/python" -c 'import lerobot_flowmpc' 2>/dev/null; then
  say "up to date ($VENV)"; exit 0
fi
ensure_disk
PY=$(find_python)
if [ ! -x "$VENV/bin/python" ]; then
  say "creating $VENV with $("$PY" --version)"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored: it is neither" || true
say "installing lerobot_policy_flowmpc (editable) with test extras; first run downloads torch (a few GB)"
"$VENV/bin/python" -m pip install -q -e ".[test]"
hash_inputs > "$STAMP"
say "done: activate with 'source $VENV/bin/activate'"
