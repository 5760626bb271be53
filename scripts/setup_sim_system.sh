#!/usr/bin/env bash
# System set-up for ManiSkill's CPU rendering: a software Vulkan newer than Debian 12's.
#
# SAPIEN needs descriptorBindingPartiallyBound, which Mesa 22's lavapipe (Debian 12) lacks ("failed to
# find a rendering device"); Mesa 25 from Debian's bookworm-backports suite has it. The backports
# entry is derived from this machine's own Debian apt source (same mirror, suite changed), so no
# mirror host is written here. Idempotent: does nothing when lavapipe from backports is installed.
set -euo pipefail
if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
have_backports_mesa() {
  dpkg-query -W -f='${Version}\n' mesa-vulkan-drivers 2>/dev/null | grep -q bpo && \
    dpkg-query -W -f='${Status}\n' libvulkan1 2>/dev/null | grep -q "install ok installed"
}
if have_backports_mesa; then
  exit 0
fi
if ! grep -q "bookworm" /etc/os-release; then
  echo "[setup-sim] not Debian 12 (bookworm): install a Vulkan driver with descriptorBindingPartiallyBound" \
       "(Mesa >= 23 lavapipe, or a GPU driver) by hand" >&2
  exit 1
fi
src=/etc/apt/sources.list.d/debian.sources
bpo=/etc/apt/sources.list.d/motvla-bookworm-backports.sources
if [ ! -f "$bpo" ]; then
  if [ -f "$src" ]; then
    # First stanza of the machine's own deb822 source, with the suite set to bookworm-backports.
    awk 'BEGIN{RS="";ORS="\n\n"} NR==1' "$src" | sed -E 's/^Suites:.*/Suites: bookworm-backports/' | \
      $SUDO tee "$bpo" >/dev/null
  elif [ -f /etc/apt/sources.list ]; then
    line=$(grep -E '^deb .* bookworm( |$)' /etc/apt/sources.list | head -n1)
    [ -n "$line" ] || { echo "[setup-sim] no bookworm entry in /etc/apt/sources.list to derive backports from" >&2; exit 1; }
    echo "$line" | sed -E 's/ bookworm( |$)/ bookworm-backports\1/' | \
      $SUDO tee /etc/apt/sources.list.d/motvla-bookworm-backports.list >/dev/null
  else
    echo "[setup-sim] no Debian apt source found to derive bookworm-backports from" >&2
    exit 1
  fi
fi
echo "[setup-sim] installing libvulkan1 and mesa-vulkan-drivers from bookworm-backports (a minute or two)"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq libvulkan1 >/dev/null
$SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
have_backports_mesa && echo "[setup-sim] done"
