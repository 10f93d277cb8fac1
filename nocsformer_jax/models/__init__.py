"""Flax models: DINOv2 backbone, DPT neck, RoIAlign, NOCSformer and Cubeformer heads."""
