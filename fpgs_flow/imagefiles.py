"""File-name suffixes fpgs-flow reads as images (order matters: style-folder expansion follows it)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
