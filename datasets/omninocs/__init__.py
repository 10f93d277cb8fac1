"""OmniNOCS TFDS dataset (folder-based builder: `tfds build datasets/omninocs`)."""
