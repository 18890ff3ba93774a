"""The projective pyramid solver: device buffers, the fused iteration kernel launches, checks."""
