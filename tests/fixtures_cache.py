"""Session fixture building the cache of the small synthetic world (owned by the preprocess code)."""
