#!/usr/bin/env bash
# MuJoCo Warp's warp-lang package for the device machine, in two parts that fit its carry limit.
# The wheel is 150 MB (its warp.so alone 300 MB): over the 64 MiB a device call carries, and the
# device image has no warp. Without its CPU compiler (warp-clang.so), examples and tests, and with
# warp.so under xz, it is about 80 MB. Part 1 also holds the wheels that the physics needs (MuJoCo
# and MJX, from .whl/), so two calls on one warm machine install everything.
#
# Here (once; about 6 min, most of it xz):   bash experiments/warp_kit.sh build
#   -> .wk1/ (physics wheels, warp.so's first 30 MB) and .wk2/ (the rest, the Python package);
#      both ignored, each under the carry limit with the working tree.
# On the device, back to back (a machine goes back after 30 s idle):
#   carry [".wk1"]:  bash experiments/warp_kit.sh stash
#   carry [".wk2"]:  bash experiments/warp_kit.sh stash && bash experiments/warp_kit.sh install
#   then: export PYTHONPATH=/tmp/site; python3 experiments/bench_physics.py --impls=jax,warp ...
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
    rm -rf .wk1 .wk2 && mkdir -p .wk1/wheels .wk2
    for w in mujoco mujoco_core mujoco_studio mujoco_mjx trimesh glfw pyopengl; do
      cp .whl/"$w"-[0-9]*.whl .wk1/wheels/
    done
    tar -C "$work/pkg" -cf - . | xz -9 > .wk2/py.tar.xz
    xz -9e -T2 -c "$work/warp.so" > "$work/warp.so.xz"
    split -b 30M -d "$work/warp.so.xz" "$work/so."
    mv "$work/so.00" .wk1/warp.so.xz.00
    for f in "$work"/so.*; do mv "$f" ".wk2/warp.so.xz.${f##*.}"; done
    sha256sum "$work/warp.so" | cut -d' ' -f1 > .wk2/warp.so.sha256
    echo "warp-lang $version" > .wk2/VERSION
    du -sh .wk1 .wk2
    for d in .wk1 .wk2; do  # the device carries 64 MiB, the working tree (about 1 MB) included
      [ "$(du -sb "$d" | cut -f1)" -lt 62000000 ] || { echo "$d is over 62 MB" >&2; exit 1; }
    done
    ;;
  stash)  # copy whichever parts this call carried where the next call finds them
    mkdir -p "$store"
    found=0
    for d in .wk1 .wk2; do
      if [ -d "$d" ]; then cp -r "$d"/* "$store"/; found=1; fi
    done
    [ "$found" = 1 ] || { echo "no .wk1/ or .wk2/ here: carry one" >&2; exit 1; }
    ls "$store"
    ;;
  install)  # unpack the stashed parts into a site directory (default /tmp/site)
    site=${2:-/tmp/site}
    for f in py.tar.xz warp.so.xz.00 warp.so.xz.01 warp.so.sha256 VERSION wheels; do  # .02 may follow
      [ -e "$store/$f" ] || { echo "missing part $f in $store: stash both parts first" >&2; exit 1; }
    done
    mkdir -p "$site"
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target "$site" "$store"/wheels/*.whl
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
