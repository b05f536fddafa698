#!/usr/bin/env bash
# Installs the Debian libraries the stack needs (Mitsuba's LLVM backend, headless EGL/OSMesa for pyrender)
# when they are missing. As root it installs them; otherwise it prints the exact apt-get line and goes on
# (the tests that need them then skip with a reason).
set -u
pkgs=(libllvm19 libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libopengl0 libosmesa6)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
line="apt-get install -y --no-install-recommends ${missing[*]}"
install=(apt-get install -y -qq --no-install-recommends "${missing[@]}")
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  echo "sysdeps: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  "${install[@]}" >/dev/null 2>&1 || { apt-get update -qq >/dev/null 2>&1; "${install[@]}" >/dev/null; } \
    || echo "sysdeps: could not install; run as root: $line"
else
  echo "sysdeps: missing Debian packages; run as root: $line"
fi
exit 0
