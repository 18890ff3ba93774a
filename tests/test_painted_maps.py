"""The painted maps as one table and one object: every map's range is enforced alike by the USD
reader and the solve, the maps of one ``PaintedMaps`` reach the iteration as the float64
reference computes it, and the object is the only way in."""

from __future__ import annotations

import dataclasses
import math
import re

import meshes
import numpy as np
import pytest
import reference
from pxr import Sdf, Usd, UsdGeom

import pyramid_warp as pw
from pyramid_warp.core.maps import PAINTED_MAPS
from pyramid_warp.errors import InputError
from pyramid_warp.usd.schema import read_painted_weights

BAD_VERTEX = 7


def _refused(valid) -> list[float]:
    """Values just outside a map's range: below it, and above it when it has an upper bound."""
    below = valid.lower - 1.0 if valid.lower_inclusive else valid.lower
    return [below] + ([valid.upper + 1.0] if valid.upper < math.inf else [])


def _accepted(valid) -> list[float]:
    """Values at the ends of a map's range (just inside an open end)."""
    return [valid.lower if valid.lower_inclusive else valid.lower + 0.5] + \
        ([valid.upper] if valid.upper < math.inf else [])


def _read_from_usd(painted, values: np.ndarray) -> np.ndarray:
    stage = Usd.Stage.CreateInMemory()
    prim = UsdGeom.Mesh.Define(stage, "/Skin").GetPrim()
    integer = painted.value_type.startswith("int")
    value_type = Sdf.ValueTypeNames.IntArray if integer else Sdf.ValueTypeNames.FloatArray
    primvar = UsdGeom.PrimvarsAPI(prim).CreatePrimvar(f"pyramid:{painted.name}", value_type, UsdGeom.Tokens.vertex)
    primvar.Set((values.astype(np.int32) if integer else values.astype(np.float32)).tolist())
    return read_painted_weights(prim, len(values), 1.0)[painted.keyword]


@pytest.fixture(scope="module")
def sphere_deformer():
    points, counts, indices = meshes.icosphere(1)
    return pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=1, solver="jacobi",
                                                                            check_interval=0))


def test_every_map_of_the_table_is_refused_outside_its_range_and_accepted_at_its_ends_by_the_reader_and_the_solve(
        sphere_deformer):
    d = sphere_deformer
    pose = d.model.rest_points * 1.05
    for painted in PAINTED_MAPS:
        for bad in _refused(painted.valid):
            values = np.full(d.num_points, _accepted(painted.valid)[0])
            values[BAD_VERTEX] = bad
            rule = f"vertex {BAD_VERTEX} has {bad:g}; values must be finite and {painted.valid.rule()}"
            with pytest.raises(InputError, match=re.escape(f"prim /Skin: {painted.usd}: {rule}")):
                _read_from_usd(painted, values)
            if painted.solve:
                with pytest.raises(ValueError, match=re.escape(f"painted map '{painted.keyword}': {rule}")):
                    d.solve(pose, maps=pw.PaintedMaps(**{painted.keyword: values}))
        for good in _accepted(painted.valid):
            values = np.full(d.num_points, good)
            np.testing.assert_array_equal(_read_from_usd(painted, values), values)
            if painted.solve:
                assert np.isfinite(d.solve(pose, maps=pw.PaintedMaps(**{painted.keyword: values}))).all()


def test_one_iteration_with_painted_attract_stiffness_edge_strain_and_pins_matches_the_float64_reference():
    points, counts, indices = meshes.icosphere(2)
    rng = np.random.default_rng(11)
    rest = points + rng.normal(scale=0.01, size=points.shape)
    pose = rest * np.array([1.3, 0.8, 1.0]) + rng.normal(scale=0.02, size=points.shape)
    n = len(rest)
    maps = pw.PaintedMaps(attract=rng.uniform(0.2, 3.0, n), stiffness=rng.uniform(0.0, 0.6, n),
                          edge_strain=rng.uniform(0.0, 2.0, n), pinned=rng.random(n) < 0.1)
    d = pw.Deformer(rest, counts, indices, config=meshes.pyramid_config(
        iterations=1, solver="jacobi", attract_weight=0.25, edge_strain_weight=2.0, edge_strain_min=0.95,
        edge_strain_max=1.02, precision="float64", check_interval=0))
    out = d.solve(pose, maps=maps)
    topology = d.model.topology
    # Each edge's weight: the setting times the mean of the painted map at its two ends.
    edge = 2.0 * 0.5 * (maps.edge_strain[d.model.ring_owner] + maps.edge_strain[topology.ring_neighbors])
    expected = reference.one_iteration(topology, d.model.coords, pose, pose, 0.25 * maps.attract, "absolute",
                                       stiffness=maps.stiffness, edge_weight=edge,
                                       edge_rest=d.model.edge_rest_length, strain=(0.95, 1.02), locked=maps.pinned)
    assert np.abs(expected - pose).max() > 1e-3  # the iteration really moves the pose
    assert np.abs(out - expected).max() <= 1e-10 * meshes.diagonal(pose)
    np.testing.assert_array_equal(out[maps.pinned], pose[maps.pinned])


def test_a_map_changed_in_place_between_solves_is_solved_as_a_fresh_deformer_solves_it(sphere_deformer):
    d = sphere_deformer
    pose = d.model.rest_points * np.array([1.2, 0.9, 1.0])
    points, counts, indices = meshes.icosphere(1)
    config = d.config
    attract = np.ones(d.num_points)
    maps = pw.PaintedMaps(attract=attract)
    first = d.solve(pose, maps=maps)
    attract[:10] = 4.0  # the same object, another painting
    second = d.solve(pose, maps=maps)
    fresh = pw.Deformer(points, counts, indices, config=config).solve(pose, maps=pw.PaintedMaps(attract=attract.copy()))
    np.testing.assert_array_equal(second, fresh)
    assert np.abs(second - first).max() > 1e-4


def test_the_maps_travel_only_as_a_painted_maps_object():
    points, counts, indices = meshes.icosphere(1)
    d = pw.Deformer(points, counts, indices, config=meshes.pyramid_config(iterations=1, solver="jacobi"))
    attract = np.ones(len(points))
    with pytest.raises(TypeError, match=r"maps must be a PaintedMaps, e\.g\. maps=PaintedMaps\(attract=values\), got dict"):
        d.solve(points, maps={"attract": attract})
    with pytest.raises(TypeError, match="attract"):
        d.solve(points, attract=attract)  # the nine keywords are gone: one way in
    with pytest.raises(TypeError, match="atract"):
        pw.PaintedMaps(atract=attract)
    with pytest.raises(dataclasses.FrozenInstanceError):
        pw.PaintedMaps().attract = attract
    # A skin's maps as the reader returns them: the collision pipeline's collision_weight is left out.
    maps = pw.PaintedMaps.of({"attract": attract, "collision_weight": attract})
    assert maps.attract is attract and dict(maps.items())["pinned"] is None
    assert "collision_weight" not in dict(maps.items())
    with pytest.raises(ValueError, match="jiggle: not a painted map"):
        pw.PaintedMaps.of({"jiggle": attract})
