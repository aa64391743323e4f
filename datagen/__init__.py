"""Dataset generation: orbits and SPICE geometry, poses for renderers, rendering, ground-truth ellipses and masks."""
