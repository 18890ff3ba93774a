"""Collisions against animated kinematic colliders: the collider descriptions (``colliders``), the
static device model (``model``: frozen once built; no frame writes it), the per-frame state
(``state``: poses, the BVHs refitted to them, per-vertex records), posing the colliders for a frame
(``poses``) and the two-pass pipeline (``pipeline``).

Built only when a scene has colliders (a stage without any never imports this package)."""

from .colliders import (
    CONCAVITY_UNKNOWN,
    DEFAULT_THICKNESS_FRACTION,
    CapsuleCollider,
    Collider,
    ColliderSettings,
    MeshCollider,
    SphereCollider,
)
from .pipeline import CollisionPipeline

__all__ = ["CONCAVITY_UNKNOWN", "DEFAULT_THICKNESS_FRACTION", "CapsuleCollider", "Collider", "ColliderSettings",
           "CollisionPipeline", "MeshCollider", "SphereCollider"]
