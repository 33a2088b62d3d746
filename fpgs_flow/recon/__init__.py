"""3D Gaussian Splatting reconstruction (INRIA recipe) on the project's
renderer: views from a manifest, initialisation, losses, densification and a
resumable trainer. Import submodules directly."""
