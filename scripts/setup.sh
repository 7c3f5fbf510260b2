#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian 12 machine (and a best effort elsewhere):
#   1. a Vulkan device for SAPIEN (mesa-vulkan-drivers from bookworm-backports when none is usable),
#   2. a virtual environment in $VENV (default .venv),
#   3. torch first ($TORCH_SPEC, default torch==2.13.0, a CPU build), so the package's range installs nothing more,
#   4. the package itself, editable, with the `dev` extras ($EXTRAS),
#   5. with `lerobot` in $EXTRAS: lerobot ($LEROBOT_SPEC) and torchvision ($TORCHVISION_SPEC) without their
#      dependencies (lerobot 0.4.4 pins torch < 2.11, which would replace the project's torch with a CUDA build);
#      the dependencies that fit come with the package's `lerobot` extra. See tdagger_dist/extras/lerobot.py.
#   6. with `dev` in $EXTRAS: Debian's chromium (/usr/bin/chromium) for the teleoperation page's browser tests
#      (tests/experts/test_teleop_browser.py; Playwright cannot download its own browser everywhere).
# Each step is skipped when already done. Override: TORCH_SPEC="torch==2.5.1" make setup, or TORCH_SPEC=skip
# to keep a torch you installed yourself.
set -euo pipefail

VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3.11}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
EXTRAS=${EXTRAS:-dev}
LEROBOT_SPEC=${LEROBOT_SPEC:-lerobot==0.4.4}
TORCHVISION_SPEC=${TORCHVISION_SPEC:-torchvision==0.28.0}
log() { printf '[setup] %s\n' "$*"; }

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }

vulkan_usable() {
  # SAPIEN needs a device with descriptorBindingPartiallyBound (Debian 12's stock Mesa 22.3 lacks it).
  command -v vulkaninfo >/dev/null 2>&1 || return 1
  local info
  info=$(vulkaninfo 2>/dev/null || true)  # captured first: grep -q would SIGPIPE vulkaninfo under pipefail
  grep -q "descriptorBindingPartiallyBound *= *true" <<<"$info"
}

setup_system() {
  if vulkan_usable; then log "vulkan: a usable device is present"; return 0; fi
  if ! grep -q '^ID=debian' /etc/os-release 2>/dev/null || ! grep -q 'VERSION_CODENAME=bookworm' /etc/os-release; then
    log "vulkan: no usable device and this is not Debian 12; install a Vulkan driver (Mesa >= 25) yourself"
    return 0
  fi
  if ! as_root true 2>/dev/null; then
    log "vulkan: no usable device and no root; run as root once to install mesa-vulkan-drivers"; return 0
  fi
  local src=/etc/apt/sources.list.d/bookworm-backports.sources
  if [ ! -f "$src" ]; then
    log "apt: adding bookworm-backports"
    as_root tee "$src" >/dev/null <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  log "apt: installing mesa-vulkan-drivers (bookworm-backports), libvulkan1, vulkan-tools"
  as_root apt-get update -qq
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq -t bookworm-backports \
    mesa-vulkan-drivers libvulkan1 vulkan-tools >/dev/null
  vulkan_usable && log "vulkan: ok" || log "vulkan: still no usable device; simulation tests will fail"
}

pip_install() {
  # Hide pip's warnings about configured-but-absent local index folders; keep pip's exit status.
  "$VENV/bin/python" -m pip --disable-pip-version-check -q install "$@" 2> >(grep -v "^WARNING: Location" >&2)
}

covers() {  # covers "<installed extras>" "<wanted extras>": every wanted extra was installed
  local want
  for want in ${2//,/ }; do [[ ",$1," == *",$want,"* ]] || return 1; done
}

setup_lerobot() {
  local want=${LEROBOT_SPEC#lerobot==}
  local have
  have=$("$VENV/bin/python" -c 'from importlib.metadata import version; print(version("lerobot"))' 2>/dev/null || true)
  if [ "$have" != "$want" ]; then
    log "lerobot: installing $LEROBOT_SPEC and $TORCHVISION_SPEC without their dependencies (they pin another torch)"
    pip_install --no-deps "$LEROBOT_SPEC" "$TORCHVISION_SPEC"
  fi
  "$VENV/bin/python" -c 'from tdagger_dist.extras.lerobot import import_lerobot; import_lerobot("lerobot.datasets.lerobot_dataset")' \
    || { log "lerobot: installed but does not import (see above)"; return 1; }
  log "lerobot: $("$VENV/bin/python" -c 'from importlib.metadata import version; print(version("lerobot"))') imports"
}

setup_browser() {
  # The teleoperation page's browser tests drive Debian's chromium through Playwright; without it they are skipped.
  if [ -x /usr/bin/chromium ]; then log "chromium: present (/usr/bin/chromium)"; return 0; fi
  if ! grep -q '^ID=debian' /etc/os-release 2>/dev/null; then
    log "chromium: not Debian; install a chromium at /usr/bin/chromium yourself, or the browser tests are skipped"
    return 0
  fi
  if ! as_root true 2>/dev/null; then
    log "chromium: absent and no root; run as root once to install it, or the browser tests are skipped"; return 0
  fi
  log "apt: installing chromium (the teleoperation page's browser tests)"
  as_root apt-get update -qq || log "apt: update failed; trying the install with the lists there are"
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq chromium >/dev/null || log "apt: chromium failed to install"
  [ -x /usr/bin/chromium ] && log "chromium: ok" || log "chromium: still absent; the browser tests will be skipped"
}

setup_venv() {
  if [ ! -x "$VENV/bin/python" ]; then
    command -v "$PYTHON" >/dev/null || PYTHON=python3
    log "venv: creating $VENV with $($PYTHON --version)"
    "$PYTHON" -m venv "$VENV"
  fi
  if [ "$TORCH_SPEC" != skip ]; then
    local want=${TORCH_SPEC#torch==}
    local have
    have=$("$VENV/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)
    if [ "$have" != "$want" ]; then log "torch: installing $TORCH_SPEC"; pip_install "$TORCH_SPEC"; fi
  fi
  local stamp="$VENV/.tdagger-installed"  # holds the extras it was installed with
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || ! covers "$(cat "$stamp")" "$EXTRAS"; then
    log "package: installing tdagger_dist[$EXTRAS] (editable)"
    pip_install -e ".[$EXTRAS]"
    printf '%s\n' "$EXTRAS" >"$stamp"
  fi
  if [[ ",$EXTRAS," == *",lerobot,"* ]]; then setup_lerobot; fi
  log "ready: $VENV"
  "$VENV/bin/python" - <<'PY'
from importlib.metadata import version
print("[setup] " + ", ".join(f"{p} {version(p)}" for p in ("torch", "mani_skill", "ray", "zarr", "numpy")))
PY
}

setup_system
if [[ ",$EXTRAS," == *",dev,"* ]]; then setup_browser; fi
setup_venv
