"""Value clips as pyramid-warp authors them: one clip set on every root prim of a layer of over
specs, its clips the layers that hold the time samples (the chunk layers ``stitch`` assembles, or
the layers several writer processes author for one run), with a manifest beside it.  Clip and
manifest asset paths are written as given (the callers make them relative to the layer's folder)."""

from __future__ import annotations

from pathlib import Path

from pxr import Sdf, Usd, Vt


def manifest_path_for(output: Path) -> Path:
    """``shot.usdc`` -> ``shot.manifest.usda`` beside it: where a layer's clip manifest goes."""
    return output.with_name(output.stem + ".manifest.usda")


def clip_set(asset_paths: list[str], active: list[tuple[float, int]], times: list[float],
             manifest_asset_path: str) -> dict:
    """The ``default`` clip set (keys of UsdClipsAPIInfoKeys): clip ``k`` of ``asset_paths`` active
    from each ``(stage time, k)`` of ``active``; stage time is clip time, with a pair at each of
    ``times`` so that the mapping is exact there (no interpolated clip time at a sample)."""
    return {
        "assetPaths": Sdf.AssetPathArray(list(asset_paths)),
        "active": Vt.Vec2dArray([(float(t), float(k)) for t, k in active]),
        "times": Vt.Vec2dArray([(float(t), float(t)) for t in times]),
        "manifestAssetPath": Sdf.AssetPath(manifest_asset_path),
    }


def author_clip_sets(layer: Sdf.Layer, clips: dict) -> None:
    """Author ``clips`` (:func:`clip_set`) on every root prim of ``layer``.  On the specs: the
    clips API would compose the layer, and so open the clips, before it is saved where their
    relative paths resolve."""
    for root in layer.rootPrims:
        root.SetInfo("clips", {"default": {**clips, "primPath": str(root.path)}})


def clip_manifest(clip_layers: list[Sdf.Layer], roots: list[Sdf.Path]) -> Sdf.Layer:
    """The manifest: which attributes under each of ``roots`` the clips hold values for."""
    manifest = Sdf.Layer.CreateAnonymous("manifest.usda")
    for root in roots:
        generated = Usd.ClipsAPI.GenerateClipManifestFromLayers(clip_layers, root)
        Sdf.CreatePrimInLayer(manifest, root)
        Sdf.CopySpec(generated, root, manifest, root)
    return manifest
