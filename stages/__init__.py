"""Stage types, one module per stage type. Every module here is imported by
the engine to register its stages, so keep module-level imports light (import
torch, cv2 and zarr inside the stage function)."""
