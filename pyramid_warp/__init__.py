"""pyramid_warp: a pyramid-coordinate soft-tissue deformer written in NVIDIA Warp.

Public API::

    import pyramid_warp as pw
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

from .core.topology import Topology, build_topology  # noqa: E402
from .deformer import Deformer, SolveStats  # noqa: E402
from .settings import SolverConfig  # noqa: E402

__all__ = ["Deformer", "SolveStats", "SolverConfig", "Topology", "build_topology"]
__version__ = "0.1.0"
