"""marse-study as a library: the protocol (config, tuning, selection, evaluation), the statistics and
claims, and the report; the command is marse_jax/cli/study.py."""
from tuning.study.stats import best_rows, claims, ratio, row, scalar_metrics, spread, versus  # noqa: F401
from tuning.study.protocol import (STRESS_KEYS, STUDY_DEFAULTS, TUNING_SECTIONS, candidates, choose_start, eval_sets,  # noqa: F401
                                   evaluate, load_study, tune_controller)
from tuning.study.report import build_summary, plots, readme, scenario_text, tuning_text  # noqa: F401
from marse_jax.config import ConfigError  # noqa: F401
