"""Collisions against animated kinematic colliders: collider descriptions and the two-pass pipeline.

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
