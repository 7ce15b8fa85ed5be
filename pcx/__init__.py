"""pcx: PolicyCleanse in JAX/MJX."""
