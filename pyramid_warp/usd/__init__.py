"""USD in and out: stage and frames, skin readers, collider readers, the delta-layer writer."""
