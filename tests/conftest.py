import jax

# References and tests run in float64 (float32 paths are tested explicitly where they exist).
jax.config.update("jax_enable_x64", True)
