"""Session fixture building the small synthetic world (owned by the synthetic-world code)."""
