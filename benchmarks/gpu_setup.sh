# Sourced by the GPU-machine scripts (on_gpu.sh, issue21_gpu.sh, study_gpu.sh): install the carried
# Warp/USD bundle into /tmp/site once per machine (../shared/tools/GPU.md: .gpu/a staged by the first
# call, .gpu/b carried by this one), unpack the carried kernel cache and point Warp at it.
mkdir -p "$OUT" /tmp/site /tmp/kc
if [ ! -d /tmp/site/warp ]; then
  cat /tmp/stage/a .gpu/b/warp.part2 | xz -d | tar -x -C /tmp/site
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpu/b/*.whl
fi
tar -xJf .gpu/kcache.tar.xz -C /tmp/kc
export WARP_CACHE_PATH=/tmp/kc/kcache
