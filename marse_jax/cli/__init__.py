"""The project's commands (argparse, plots, output folders); the library they run is ``marse_jax`` and ``tuning``."""
