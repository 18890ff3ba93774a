"""The usd-wg characters as arrays for the quality study: per skinned mesh its rest (bind) pose, its
topology and the linear-blend-skinned input of every frame, world space, read by pyramid_warp's own
USD reader (the same input ``deform`` solves).  Cached as .npz beside the study's outputs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import os

import numpy as np

#: The characters: $PYRAMID_WARP_ASSETS, else ../shared/assets/usd-wg beside the checkout.
ASSETS = Path(os.environ.get("PYRAMID_WARP_ASSETS", Path(__file__).resolve().parents[2] / "shared/assets/usd-wg"))
CHARACTERS = {
    "CesiumMan": "CesiumMan.usdz",
    "Elephant": "SoC-ElephantWithMonochord.usdc",
    "RiggedFigure": "RiggedFigure.usdz",
    "RiggedSimple": "RiggedSimple.usdz",
}
#: Frames read per character: every frame, except the Elephant's 3023, sampled every 30th frame
#: (half a second at its 60 time codes per second), which still spans the whole performance.
FRAME_STRIDE = {"Elephant": 30}


@dataclass
class SkinnedMesh:
    character: str
    path: str
    rest: np.ndarray  # (N, 3) bind pose, world space
    counts: np.ndarray
    indices: np.ndarray
    times: np.ndarray  # (F,) time codes
    frames: np.ndarray  # (F, N, 3) skinned input per time code

    @property
    def label(self) -> str:
        return self.character if self.path.count("/") < 1 else f"{self.character}:{self.path.rsplit('/', 1)[-1]}"


def asset_path(character: str, assets: Path = ASSETS) -> Path:
    return Path(assets) / CHARACTERS[character]


def load_character(character: str, assets: Path = ASSETS, cache: Path | None = None,
                   stride: int | None = None, device: str = "cpu") -> list[SkinnedMesh]:
    """Every skinned mesh of ``character`` with its input on the frame grid (cached in ``cache``)."""
    stride = stride if stride is not None else FRAME_STRIDE.get(character, 1)
    if cache is not None:
        file = Path(cache) / f"{character}_s{stride}.npz"
        if file.is_file():
            return _from_npz(character, np.load(file, allow_pickle=False))
    meshes = _read(character, asset_path(character, assets), stride, device)
    if cache is not None:
        Path(cache).mkdir(parents=True, exist_ok=True)
        _to_npz(meshes, Path(cache) / f"{character}_s{stride}.npz")
    return meshes


def _read(character: str, path: Path, stride: int, device: str = "cpu") -> list[SkinnedMesh]:
    from pyramid_warp.usd.reader import load_skins
    from pyramid_warp.usd.stage import find_skel_bindings
    from pyramid_warp.usd.stage import make_frame_grid, open_stage, read_stage_metrics

    stage = open_stage(path)
    metrics = read_stage_metrics(stage)
    prims = [stage.GetPrimAtPath(p) for p in sorted(find_skel_bindings(stage))]
    skins = load_skins(stage, prims, device, reference_time=metrics.start)  # skinned where the study runs
    grid = make_frame_grid(f"{metrics.start:g}:{metrics.end:g}x{stride}" if stride > 1 else None, metrics.start, metrics.end)
    meshes = []
    for skin in skins:
        rest, _ = skin.rest_points(None, grid.times[0])
        frames = np.stack([skin.world_points(t).numpy().astype(np.float64) for t in grid.times])
        meshes.append(SkinnedMesh(character, str(skin.path), rest, np.asarray(skin.face_vertex_counts),
                                  np.asarray(skin.face_vertex_indices), np.asarray(grid.times, np.float64), frames))
    return meshes


def _to_npz(meshes: list[SkinnedMesh], file: Path) -> None:
    arrays = {}
    for m, mesh in enumerate(meshes):
        for name in ("rest", "counts", "indices", "times", "frames"):
            arrays[f"{m}_{name}"] = getattr(mesh, name)
        arrays[f"{m}_path"] = np.array(mesh.path)
    np.savez_compressed(file, **arrays)


def _from_npz(character: str, data) -> list[SkinnedMesh]:
    meshes, m = [], 0
    while f"{m}_rest" in data:
        meshes.append(SkinnedMesh(character, str(data[f"{m}_path"]), data[f"{m}_rest"], data[f"{m}_counts"],
                                  data[f"{m}_indices"], data[f"{m}_times"], data[f"{m}_frames"]))
        m += 1
    return meshes
