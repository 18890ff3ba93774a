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


def uncached_modules(names: list[str], device: str, cache_dir: str | None = None) -> list[str]:
    """Those of ``names`` whose build for ``device`` Warp's kernel cache lacks: all of them on a
    first run, the changed ones after an update.  Warp keeps a build in the folder named by the
    module's identifier (its name and the hash of its code and options) for the block size it
    loads with: 1 for a CPU launch, the module's own for CUDA."""
    cache_dir = wp.config.kernel_cache_dir if cache_dir is None else cache_dir
    cpu = wp.get_device(device).is_cpu
    missing = []
    for name in names:
        module = wp.get_module(name)
        identifier = module.get_module_identifier(block_dim=1 if cpu else module.options["block_dim"])
        if not os.path.isdir(os.path.join(cache_dir, identifier)):
            missing.append(name)
    return missing


def load_kernels(device: str, with_collisions: bool, note=None) -> float:
    """Compile (first run) or load every kernel module the run uses on ``device``; calls
    ``note(text)`` first when some must be compiled.  Returns the seconds it took."""
    names = kernel_modules(with_collisions)
    if note is not None and uncached_modules(names, device):
        note(COMPILE_NOTE.format(cache=wp.config.kernel_cache_dir))
    start = time.perf_counter()
    wp.force_load(device=device, modules=[wp.get_module(name) for name in names])
    return time.perf_counter() - start
