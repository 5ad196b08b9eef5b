"""heracles-jax: Heracles (iFSQ tracker + flow-matching middleware) for the Unitree G1 in JAX/MJX."""
