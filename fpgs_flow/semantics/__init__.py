"""Scene semantic field: encoders (DINO ViT-S/8, DINOv2 ViT-S/14, label maps),
guided filtering, per-frame feature stores, the per-scene 384->16->384
autoencoder, lifting latents onto Gaussians, and debug views.

Submodules import torch/cv2 lazily where they can; import what you need, e.g.
``from fpgs_flow.semantics.autoencoder import SemanticAutoencoder``.
"""
