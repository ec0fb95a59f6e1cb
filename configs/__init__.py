"""ml_collections configs; installed as the subpackage ``xoftr_jax.configs``."""
