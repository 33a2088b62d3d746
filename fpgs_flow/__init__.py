"""fpgs-flow: a dataflow pipeline for large-scale and 4D 3D Gaussian scenes and
their feed-forward photorealistic stylisation (FPGS)."""

__version__ = "0.1.0"
