"""Command-line tools (checkpoint conversion, dataset utilities)."""
