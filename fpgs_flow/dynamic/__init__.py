"""4D driving scenes (VEGS-style): static background Gaussians plus
per-instance Gaussians in box-local unit cubes moved by per-frame boxes.
See docs/dynamic.md."""
