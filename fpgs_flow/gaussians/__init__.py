"""Gaussian core: the zarr store, .ply/.splat files, cameras and rendering.

Import submodules directly (``fpgs_flow.gaussians.store``, ``.camera``,
``.render``, ``.ply``); this package import stays light."""
