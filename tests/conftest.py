import os

from marse_jax.sharding import cpu_codegen_flags

# The suite's time is mostly XLA compiling (measured over the whole suite with jax.monitoring: backend
# compile 1 133 of 1 990 worker-seconds, tracing and lowering 543 more), and the programs are large
# scalar graphs (the Newton-Euler model: ~26 000 multiplies and adds in one closed-loop rollout of
# test_tuning) that each test runs for a few hundred steps. So the tests ask LLVM for no
# optimisation: the same XLA program, compiled faster (that rollout: 13.8 -> 8.5 s; the suite's
# backend compile 1 133 -> 598 worker-seconds in two runs an hour apart), run slower (0.05 -> 0.07 s), which short horizons do
# not notice. Results differ by rounding only: every test has a tolerance, and
# the one start that amplified rounding (a Coulomb sign of a ~1e-14 velocity, test_mjx) now starts
# off that knife edge. The commands and benchmarks keep XLA's default level; set XLA_FLAGS with
# --xla_backend_optimization_level=N to run the tests at another level.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
cpu_codegen_flags()  # before the first computation; see marse_jax/sharding.py

import jax  # noqa: E402

# References and tests run in float64 (float32 paths are tested explicitly where they exist).
jax.config.update("jax_enable_x64", True)
