"""Cache schema (cache.py), the window dataset (dataset.py) and its targets (targets.py)."""
