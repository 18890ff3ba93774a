"""Loading the run's Warp kernels before the first bind, so that compiling them (a first run with an
empty kernel cache) is said before it starts and timed apart from binding and solving."""

from __future__ import annotations

import importlib
import os
import sys
import time

import warp as wp

KERNEL_PACKAGE = "pyramid_warp.kernels"
#: Said before the kernels load when Warp's kernel cache holds none of a kernel module's builds.
COMPILE_NOTE = "compiling kernels (first run only; later runs load them from Warp's kernel cache, {cache})"


def kernel_modules(with_collisions: bool) -> list[str]:
    """The kernel modules a run imports: the solver's, the quality figures', and the colliders' when used."""
    for module in ("pyramid_warp.deformer", "pyramid_warp.quality"):
        importlib.import_module(module)
    if with_collisions:
        importlib.import_module("pyramid_warp.collision.pipeline")
    return sorted(name for name in sys.modules if name.startswith(KERNEL_PACKAGE + "."))


def uncached_modules(names: list[str], cache_dir: str | None = None) -> list[str]:
    """Those of ``names`` that Warp's kernel cache holds no build of (the cache names a build
    ``wp_<module>_<hash>``): on a first run, all of them."""
    cache_dir = wp.config.kernel_cache_dir if cache_dir is None else cache_dir
    try:
        entries = os.listdir(cache_dir)
    except OSError:
        return list(names)
    built = {entry[3:].rpartition("_")[0] for entry in entries if entry.startswith("wp_")}
    return [name for name in names if name not in built]


def load_kernels(device: str, with_collisions: bool, note=None) -> float:
    """Compile (first run) or load every kernel module the run uses on ``device``; calls
    ``note(text)`` first when some must be compiled.  Returns the seconds it took."""
    names = kernel_modules(with_collisions)
    if note is not None and uncached_modules(names):
        note(COMPILE_NOTE.format(cache=wp.config.kernel_cache_dir))
    start = time.perf_counter()
    wp.force_load(device=device, modules=[wp.get_module(name) for name in names])
    return time.perf_counter() - start
