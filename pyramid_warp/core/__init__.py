"""Static bind data: one-ring topology and welding, pyramid coordinates, the device ``Model``."""
