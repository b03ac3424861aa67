"""The project's random streams, named in one place.

Every random number of a run comes from one of these streams of a root seed (``train.seed``,
``study.seed`` or ``marse-mc --seed``): a stream is ``fold_in(PRNGKey(seed), fold)``, the tuner's
training stream folds in the step number instead (below TRAINING_STEPS), and the Monte-Carlo stream
folds the draw's index into its own key. The folds are distinct by construction (:data:`FOLDS`,
checked at import), so no two streams of any seeds share a key: a Monte-Carlo run or a study's
evaluation never repeats a tuning run's training, validation or held-out draws, whatever the seeds.

    key = streams.key("validation", seed)          # the tuner's validation draws
    key = streams.training_key(seed, step)         # a training step's batch
    key = streams.monte_carlo_key(seed)            # draw i: fold_in(key, i)
"""
from __future__ import annotations

import jax

TRAINING_STEPS = 10**6  # training step k: fold_in(PRNGKey(seed), k), k < TRAINING_STEPS

FOLDS = {
    "held-out": 10**6,  # the report's held-out draws (marse-tune, Objective.heldout_key)
    "recheck": 2 * 10**6,  # a second held-out set (benchmarks/heldout_recheck.py)
    "validation": 3 * 10**6,  # the tuner's validation draws: the start and the validated iterates
    "selection": 3 * 10**6 + 1,  # choosing among tuning methods (benchmarks/tuner_vs_baselines.py)
    "study validation": 4 * 10**6,  # marse-study's choice of each law's gains (of study.seed)
    "initial-gain grid": 5 * 10**6,  # the draws the initial-gain grids are scored on (marse_jax/cli/initial_gains.py)
    "monte carlo": 6 * 10**6,  # marse-mc's draws and the study's evaluation sets: draw i is fold_in(this key, i)
}
assert len(set(FOLDS.values())) == len(FOLDS) and min(FOLDS.values()) >= TRAINING_STEPS


def key(stream: str, seed: int):
    """The key of a named stream (:data:`FOLDS`) of ``seed``."""
    if stream not in FOLDS:
        raise ValueError(f"unknown random stream {stream!r}; the streams are {list(FOLDS)}")
    return jax.random.fold_in(jax.random.PRNGKey(seed), FOLDS[stream])


def training_key(seed: int, step):
    """The key of training step ``step`` of ``seed`` (``step`` may be traced)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), step)


def monte_carlo_key(seed: int):
    """The Monte-Carlo stream's key: draw i is fold_in(this, i) (:func:`marse_jax.draws.sample_indexed`)."""
    return key("monte carlo", seed)
