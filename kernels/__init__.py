"""Warp kernels of pyramid_warp: pure functions of arrays, no Python objects, no host logic.

Each submodule is one Warp module; all of its kernels are defined at import time, before any launch,
so that a launch never forces a recompile.
"""
