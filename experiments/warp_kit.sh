#!/usr/bin/env bash
# MuJoCo Warp's warp-lang package for the device machine, in parts that fit its carry limit.
# The wheel is 150 MB (its warp.so alone 300 MB): over the 64 MiB a device call carries, and the
# device image has no warp. Without its CPU compiler (warp-clang.so), examples and tests, and with
# warp.so under xz, it is about 80 MB: two parts, each carried by its own call on one warm machine.
#
# Here (once; about 6 min, most of it xz):   bash experiments/warp_kit.sh build
#   -> .wk1/ (the Python package and warp.so's first part) and .wk2/ (the rest); both ignored.
# On the device, one call each, back to back (a machine goes back after 30 s idle):
#   carry [".wk1"]:  bash experiments/warp_kit.sh stash
#   carry [".wk2"]:  bash experiments/warp_kit.sh stash && bash experiments/warp_kit.sh install /tmp/site
set -euo pipefail
cd "$(dirname "$0")/.."
store=/tmp/fsjax-warp-kit
case "${1:-}" in
  build)
    mjx_wheel=$(ls .whl/mujoco_mjx-*.whl 2>/dev/null | head -1)
    [ -n "$mjx_wheel" ] || { echo "no .whl/mujoco_mjx-*.whl: run ../shared/device/wheels.sh first" >&2; exit 1; }
    # The warp-lang version that this mujoco-mjx pins (its "warp" extra).
    version=$(unzip -p "$mjx_wheel" '*/METADATA' | sed -n 's/^Requires-Dist: warp-lang==\([0-9.]*\).*/\1/p')
    [ -n "$version" ] || { echo "$mjx_wheel pins no warp-lang version" >&2; exit 1; }
    work=$(mktemp -d)
    trap 'rm -rf "$work"' EXIT
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
      --implementation cp --platform manylinux_2_28_x86_64 -d "$work/dl" "warp-lang==$version"
    python3 -m zipfile -e "$work"/dl/warp_lang-*.whl "$work/pkg"
    rm -rf "$work/pkg/warp/examples" "$work/pkg/warp/tests" "$work/pkg/warp/bin/warp-clang.so"
    mv "$work/pkg/warp/bin/warp.so" "$work/warp.so"
    rm -rf .wk1 .wk2 && mkdir -p .wk1 .wk2
    tar -C "$work/pkg" -cf - . | xz -9 > .wk1/py.tar.xz
    xz -9e -T2 -c "$work/warp.so" > "$work/warp.so.xz"
    split -n 2 -d "$work/warp.so.xz" "$work/so."
    mv "$work/so.00" .wk1/warp.so.xz.00
    mv "$work/so.01" .wk2/warp.so.xz.01
    sha256sum "$work/warp.so" | cut -d' ' -f1 > .wk2/warp.so.sha256
    echo "warp-lang $version" > .wk1/VERSION
    du -sh .wk1 .wk2
    ;;
  stash)  # copy whichever parts this call carried where the next call finds them
    mkdir -p "$store"
    found=0
    for d in .wk1 .wk2; do
      if [ -d "$d" ]; then cp "$d"/* "$store"/; found=1; fi
    done
    [ "$found" = 1 ] || { echo "no .wk1/ or .wk2/ here: carry one" >&2; exit 1; }
    ls "$store"
    ;;
  install)  # unpack the stashed parts into a site directory (default /tmp/site)
    site=${2:-/tmp/site}
    for f in py.tar.xz warp.so.xz.00 warp.so.xz.01 warp.so.sha256; do
      [ -f "$store/$f" ] || { echo "missing part $f in $store: stash both parts first" >&2; exit 1; }
    done
    mkdir -p "$site"
    xz -dc "$store/py.tar.xz" | tar -C "$site" -xf -
    cat "$store"/warp.so.xz.0? | xz -dc > "$site/warp/bin/warp.so.partial"
    echo "$(cat "$store/warp.so.sha256")  $site/warp/bin/warp.so.partial" | sha256sum -c --quiet
    mv "$site/warp/bin/warp.so.partial" "$site/warp/bin/warp.so"
    echo "installed $(cat "$store/VERSION") into $site"
    ;;
  *)
    echo "usage: $0 build | stash | install [site-dir]" >&2
    exit 2
    ;;
esac
