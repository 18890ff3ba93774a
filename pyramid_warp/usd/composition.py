"""Where the delta layer may say something about a prim, and where it must say it.

* Instance proxies and instance prototypes (``/__Prototype_N``) cannot be overridden from a layer:
  proxies ignore overrides, and a prototype path is not a path of any layer, so an ``over`` written
  there is an unknown root prim that crashes viewers opening it.
* A prim defined inside a selected variant (``lod = "high"``) must be overridden inside the same
  variant: an ``over`` outside it applies to whichever variant is selected later, and puts the
  deformed points of one variant on the mesh of another.  :func:`delta_spec_path` gives the path with
  the variant selections the prim's points come from (``/Char{lod=high}Body``), which
  ``Sdf.CreatePrimInLayer`` turns into the nested ``variantSet`` specs.
"""

from __future__ import annotations

from pxr import Pcp, Sdf, Usd, UsdGeom


def editability_problem(prim: Usd.Prim) -> str | None:
    """Why the delta layer cannot override ``prim``, or None when it can."""
    if prim.IsInPrototype() or prim.IsPrototype():
        return (f"{prototype_problem(prim)}; no layer can override a prototype: make one instance editable "
                "(instanceable = false) and select the mesh there")
    if prim.IsInstanceProxy():
        return (f"prim {prim.GetPath()} is inside an instance, where overrides do not apply; "
                "make its instance editable (instanceable = false)")
    return None


def prototype_problem(prim: Usd.Prim) -> str:
    """What a prototype path is (``/__Prototype_1/Body``), and where its instances show it."""
    root = prim.GetPath().GetPrefixes()[0]
    relative = prim.GetPath().MakeRelativePath(root)
    instances = prim.GetStage().GetPrimAtPath(root).GetInstances()
    shown = [str(i.GetPath().AppendPath(relative)) if relative != Sdf.Path(".") else str(i.GetPath())
             for i in instances[:3]]
    where = f" (its instances show it as {', '.join(shown)}{', ...' if len(instances) > 3 else ''})" if shown else ""
    return f"prim {prim.GetPath()} is inside the instance prototype {root}{where}"


def meshes_inside_instances(stage: Usd.Stage) -> list[str]:
    """Mesh prims reachable only through instances (instance proxies), for error listings."""
    return [str(p.GetPath()) for p in stage.Traverse(Usd.TraverseInstanceProxies())
            if p.IsInstanceProxy() and p.IsA(UsdGeom.Mesh)]


def prims_inside_instances(stage: Usd.Stage, predicate) -> list[Usd.Prim]:
    """Instance proxies for which ``predicate(prim)`` holds (e.g. a pyramid:role found inside an instance)."""
    return [p for p in stage.Traverse(Usd.TraverseInstanceProxies()) if p.IsInstanceProxy() and predicate(p)]


def contributing_variant_selections(prim: Usd.Prim) -> dict[Sdf.Path, list[tuple[str, str]]]:
    """The variant selections that the prim's ``points`` come from: owner prim path (root
    namespace) -> [(variant set, selection), ...], outermost first.

    The chain of variant arcs above the node that holds the strongest ``points`` opinion; variants
    that only add other opinions (a ``look`` variant setting a colour) are not in it, so switching
    them keeps the deformation.  A mesh without points falls back to every variant with opinions
    on the prim."""
    selections: dict[Sdf.Path, list[tuple[str, str]]] = {}

    def record(node) -> None:
        owner, pair = _variant_owner(node.path)
        if owner is None:
            return
        root_owner = node.mapToRoot.MapSourceToTarget(owner.StripAllVariantSelections())
        if root_owner and not root_owner.isEmpty:
            pairs = selections.setdefault(root_owner, [])
            if pair not in pairs:
                pairs.insert(0, pair)  # recorded innermost first

    points = prim.GetAttribute(UsdGeom.Tokens.points)
    node = points.GetResolveInfo().GetNode() if points and points.HasAuthoredValue() else None
    if node:
        while node:
            if node.arcType == Pcp.ArcTypeVariant:
                record(node)
            node = node.parent
        return selections

    def visit(node) -> bool:
        contributes = bool(node.hasSpecs)
        for child in node.children:
            contributes = visit(child) or contributes
        if contributes and node.arcType == Pcp.ArcTypeVariant:
            record(node)
        return contributes

    visit(prim.GetPrimIndex().rootNode)
    return selections


def _variant_owner(path: Sdf.Path) -> tuple[Sdf.Path | None, tuple[str, str]]:
    """The prim that owns the innermost variant selection of a variant node's path, and that selection."""
    for prefix in reversed(path.GetPrefixes()):
        if prefix.IsPrimVariantSelectionPath():
            return prefix.GetParentPath(), prefix.GetVariantSelection()
    return None, ("", "")


def delta_spec_path(prim: Usd.Prim) -> Sdf.Path:
    """The path at which a layer stacked over the input overrides ``prim``: its composed path, with
    the contributing variant selections of it and its ancestors inserted (``/Char{lod=high}Body``)."""
    selections = contributing_variant_selections(prim)
    path = Sdf.Path.absoluteRootPath
    for prefix in prim.GetPath().GetPrefixes():
        path = path.AppendChild(prefix.name)
        for variant_set, selection in selections.get(prefix, ()):
            path = path.AppendVariantSelection(variant_set, selection)
    return path


def spec_path_of_ancestor(spec_path: Sdf.Path, ancestor: Sdf.Path) -> Sdf.Path:
    """The prefix of ``spec_path`` (a :func:`delta_spec_path`) that addresses ``ancestor``, with the
    variant selections above it (``/Char{lod=high}Body`` -> ``/Char`` for ``/Char``)."""
    for prefix in spec_path.GetPrefixes():
        if not prefix.IsPrimVariantSelectionPath() and prefix.StripAllVariantSelections() == ancestor:
            return prefix
    raise ValueError(f"{ancestor} is not an ancestor of {spec_path}")


__all__ = ["contributing_variant_selections", "delta_spec_path", "editability_problem", "meshes_inside_instances",
           "prims_inside_instances", "prototype_problem", "spec_path_of_ancestor"]
