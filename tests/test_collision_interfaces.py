"""The collision kernels' interfaces: a skin vertex's records travel as one ``CollisionRecords``
bundle, as the collider tables travel as their structs, so that no signature lists them array by
array and the set-up, the passes and the report cannot disagree on which array is which."""

import warp as wp

from pyramid_warp.kernels import ccd, collider_setup, collision, collision_types, friction, narrow_phase

MODULES = (ccd, collider_setup, collision, collision_types, friction, narrow_phase)
RECORDS = collision_types.CollisionRecords
#: The longest signature allowed in the collision kernels (resolve_step and pass1_substep take
#: this many: the colliders, the records, the step and its pose).
MOST_ARGUMENTS = 15


def signatures():
    """(name, [(argument, type)]) of every kernel and ``@wp.func`` the collision modules define."""
    for module in MODULES:
        for name, obj in vars(module).items():
            if isinstance(obj, wp.Kernel) and obj.module.name == module.__name__:
                yield name, [(a.label, a.type) for a in obj.adj.args]
            elif isinstance(obj, wp.Function) and obj.func.__module__ == module.__name__:
                yield name, list(obj.input_types.items())


def test_every_collision_signature_is_read():
    names = dict(signatures())
    assert {"pass1_substep", "pass2_resolve", "resolve_step", "contact_tangential", "mesh_concavity",
            "moving_mesh_crossing", "capsule_pose"} <= set(names)


def test_the_record_arrays_travel_as_one_bundle():
    loose = [(name, arg) for name, args in signatures() for arg, kind in args
             if arg in RECORDS.vars and isinstance(kind, wp.array)]
    assert not loose, f"record arrays passed one by one (pass the CollisionRecords bundle): {loose}"
    takers = {name for name, args in signatures() if any(kind is RECORDS for _, kind in args)}
    assert {"pass1_substep", "pass2_resolve", "resolve_step", "contact_tangential", "held_by_any", "summarize",
            "begin_frame_reset", "history_reset"} <= takers


def test_collision_signatures_stay_short():
    long = {name: len(args) for name, args in signatures() if len(args) > MOST_ARGUMENTS}
    assert not long, f"signatures longer than {MOST_ARGUMENTS} arguments (bundle them): {long}"
