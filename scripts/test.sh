#!/usr/bin/env bash
# The whole test suite, on a new machine too: installs what is missing, then runs cargo test.
#
# - Debian's libllvm19 (Mitsuba's fast llvm_ad_rgb variant; without it relockit falls back to
#   scalar_rgb), python3-venv, fonts-dejavu-core (the labels of the evaluation's plots) and
#   mesa-vulkan-drivers (the Rerun viewer renders headless with Mesa's software Vulkan, for the
#   tests' screenshots), when run as root on Debian/Ubuntu and they are missing.
# - The rerun CLI (PyPI rerun-sdk==0.36.3, the SDK version relockit links) in a venv under the
#   cache folder, for `rerun rrd verify` in the tests.
# - relockit creates its own Mitsuba venv on first use (same cache folder).
set -euo pipefail
cd "$(dirname "$0")/.."

RERUN_VERSION=0.36.3
CACHE="${RELOCKIT_CACHE_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/relockit}"

have_llvm19() {
  local f
  for f in /usr/lib/*-linux-gnu/libLLVM-19.so* /usr/lib/*-linux-gnu/libLLVM.so.19* /usr/lib/llvm-19/lib/libLLVM*.so*; do
    [ -e "$f" ] && return 0
  done
  return 1
}
have_venv() { python3 -c 'import venv, ensurepip' >/dev/null 2>&1; }

need=()
have_llvm19 || need+=(libllvm19)
have_venv || need+=(python3-venv)
[ -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || [ -n "${RELOCKIT_FONT:-}" ] || need+=(fonts-dejavu-core)
compgen -G '/usr/share/vulkan/icd.d/lvp_icd*.json' >/dev/null || need+=(mesa-vulkan-drivers)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "warning: missing ${need[*]} (install them for the fast Mitsuba variant); continuing" >&2
  fi
fi

RERUN_VENV="$CACHE/rerun-sdk-$RERUN_VERSION"
if [ ! -x "$RERUN_VENV/bin/rerun" ]; then
  echo "installing the rerun CLI (rerun-sdk==$RERUN_VERSION) into $RERUN_VENV"
  rm -rf "$RERUN_VENV"
  python3 -m venv "$RERUN_VENV"
  "$RERUN_VENV/bin/pip" install --quiet --disable-pip-version-check "rerun-sdk==$RERUN_VERSION"
fi
export RELOCKIT_RERUN="$RERUN_VENV/bin/rerun"

cargo test --workspace "$@"
