"""The OmniNOCS TFDS builder (`omninocs_dataset_builder`), with its CITATIONS.bib."""
