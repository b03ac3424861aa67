from marse_jax.sharding import cpu_codegen_flags

cpu_codegen_flags()  # before the first computation; see marse_jax/sharding.py

import jax

# References and tests run in float64 (float32 paths are tested explicitly where they exist).
jax.config.update("jax_enable_x64", True)
