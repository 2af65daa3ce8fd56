#!/bin/bash
# MJX's Warp backend needs warp-lang (149 MB), more than one device call may carry (64 MiB,
# the working tree included). So the wheel travels in parts, one call each, on one warm
# machine (it goes back after 30 s idle: make the calls one after another at once).
#   here:    bash scripts/warp_parts.sh split        # -> .warp/part.00, .01, .02 (ignored by git)
#   device:  bash scripts/warp_parts.sh keep         # with carry [".warp/part.NN"]: copy it to /tmp/warp
#   device:  bash scripts/warp_parts.sh install      # with carry [".whl"], after every part is kept
# `install` joins the parts, checks the sha256 that `split` wrote, and installs the wheel into
# /tmp/site beside the other wheels; then `bash scripts/gpu_visit.sh warp` runs bench/warp_step.py.
set -e
WHEEL=warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl
case "$1" in
split)
  mkdir -p .warp /tmp/warpdl
  grep -qx "/.warp/" .git/info/exclude || echo "/.warp/" >> .git/info/exclude
  [ -f /tmp/warpdl/$WHEEL ] || python3 -m pip download -q --no-deps --only-binary=:all: \
    --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 -d /tmp/warpdl warp-lang==1.18.0
  rm -f .warp/part.*; split -b 50M -d /tmp/warpdl/$WHEEL .warp/part.
  (cd /tmp/warpdl && sha256sum $WHEEL) > .warp/SHA256
  ls -la .warp ;;
keep)
  mkdir -p /tmp/warp && cp .warp/part.* .warp/SHA256 /tmp/warp/ && ls -la /tmp/warp ;;
install)
  cd /tmp/warp && cat part.* > $WHEEL && sha256sum -c SHA256
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site /tmp/warp/$WHEEL
  echo "warp-lang installed into /tmp/site" ;;
*) echo "usage: warp_parts.sh split|keep|install"; exit 2 ;;
esac
