"""Dataset sources (synthetic, vlmaps, scannet, mesh) and the prepared-dataset store."""
