"""Feed-forward photorealistic stylisation of Gaussian scenes (FPGS): style
networks, style dictionary, streamed local AdaIN. See docs/stylization.md."""
