"""Scenes: the labelled mesh, the procedural apartments, GT sampling, ray-cast rendering."""
