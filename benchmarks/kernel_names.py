"""Which of the package's kernel modules a kernel belongs to, for the profiles' per-module splits
(``profile_solve.py``, ``bench_shot.py``): CUDA activities and launches name a kernel by its key,
the sweep's variants are modules of their own, and both are filed under the module that defines them."""

from __future__ import annotations

import importlib
import pkgutil

import warp as wp

import pyramid_warp.kernels as kernels_package


def kernel_modules() -> dict[str, str]:
    """Kernel key -> the full name of its module (``"pyramid_warp.kernels.collision"``), for every
    kernel of the package; the sweep's variants (``kernels.pyramid.SWEEP_VARIANTS``) under
    ``kernels.pyramid``."""
    keys = {}
    for info in pkgutil.iter_modules(kernels_package.__path__):
        module = importlib.import_module(f"{kernels_package.__name__}.{info.name}")
        for value in vars(module).values():
            if isinstance(value, wp.Kernel):
                keys[value.key] = module.__name__
        for variant in getattr(module, "SWEEP_VARIANTS", ()):
            keys[variant.kernel_name] = module.__name__
    return keys


def kernel_key(activity: str, keys: dict[str, str]) -> str:
    """The kernel key of a CUDA activity's kernel name (``<key>_<hash>...``): the longest key it
    starts with, or the name itself for a kernel outside the package."""
    for key in sorted(keys, key=len, reverse=True):
        if activity == key or activity.startswith(key + "_"):
            return key
    return activity
