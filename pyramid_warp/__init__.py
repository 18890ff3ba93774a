"""pyramid_warp: a pyramid-coordinate soft-tissue deformer written in NVIDIA Warp.

Public API (docs/python_api.md)::

    import pyramid_warp as pw
    # A whole stage, as the pyramid-warp command does it: read, deform, write the delta layer.
    report = pw.deform_stage("shot.usd", "shot_deformed.usdc", frames="1001:1100", iterations=40)
    pw.inspect_stage("shot.usd")["deform_would"]      # "run" or "refuse", without solving
    # One mesh, arrays in and out.
    d = pw.Deformer(rest_points, face_vertex_counts, face_vertex_indices,
                    config=pw.SolverConfig(iterations=20, solver="chebyshev"), device="cpu")
    out = d.solve(input_points)
    d.stats
"""

from pathlib import Path as _Path

# An installed distribution maps the top-level kernels/ folder to pyramid_warp.kernels.  A plain
# source checkout on PYTHONPATH (how the package runs on the GPU machine) has no such folder inside
# the package, so the checkout root joins the package search path and kernels/ resolves there.
_checkout_root = _Path(__file__).resolve().parent.parent
if not (_Path(__file__).parent / "kernels").is_dir() and (_checkout_root / "kernels" / "__init__.py").is_file():
    __path__.append(str(_checkout_root))  # noqa: F821 - __path__ is defined for packages

# The public names load on first use (PEP 562), so that a part that needs no Warp, such as the
# USD writer process, starts without importing it.
_PUBLIC = {"Deformer": ".deformer", "SolveStats": ".deformer", "SolverConfig": ".settings",
           "Topology": ".core.topology", "build_topology": ".core.topology",
           "deform_stage": ".api", "inspect_stage": ".api", "InputError": ".errors"}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'pyramid_warp' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
from .version import __version__  # noqa: E402,F401
