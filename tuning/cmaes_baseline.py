"""A gradient-free baseline on the same loss: CMA-ES (the `cmaes` library) over the same
unconstrained parameters (log gains, logistic mu) that the gradient tuner moves.

Budget: the same number of rollouts as the gradient run (steps x seeds). Each generation draws one
plant and noise seed per candidate from the training stream of keys (common random numbers across
the candidates of a generation), evaluates the whole population in one vmapped, compiled forward
batch, and tells CMA-ES the costs. Rollouts use the exact sign (CMA-ES needs no smoothing).
The result is the distribution mean of the last generation.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from marse_jax.sharding import shard_batch
from tuning import loss as L


def flatten(theta: dict):
    """(vector, unflatten) of a {name: array} parameter dict, names in sorted order."""
    names = sorted(theta)
    shapes = [np.shape(theta[k]) for k in names]
    sizes = [int(np.prod(s)) for s in shapes]
    vec = np.concatenate([np.ravel(np.asarray(theta[k])) for k in names])

    def unflatten(v):
        out, i = {}, 0
        for k, s, n in zip(names, shapes, sizes):
            out[k] = jnp.reshape(v[i:i + n], s)
            i += n
        return out

    return vec, unflatten


def run_cmaes(sc: L.Scenario, base, theta0: dict, budget: int, seed: int = 0, sigma: float = 0.5,
              population_size: int | None = None, log=print):
    """CMA-ES on the scenario's per-rollout cost; ``budget`` rollouts in all.
    Returns (theta, history) with history a list of {"generation", "rollouts", "mean_cost", "best_cost"}."""
    from cmaes import CMA

    x0, unflatten = flatten(theta0)
    n = x0.size
    pop = population_size or 4 + int(3 * math.log(n))
    n_dev = jax.device_count()
    pop = -(-pop // n_dev) * n_dev  # a multiple of the device count: the population is split over them
    pop = max(2, min(pop, budget // 2))  # at least two generations
    gens = budget // pop
    opt = CMA(mean=x0.astype(np.float64), sigma=sigma, population_size=pop, seed=seed)

    def cost(v, plant, key):
        return L.rollout_cost(L.from_theta(unflatten(v), base), plant, key, sc, exact_sign=True)[0]

    @jax.jit
    def population_cost(X, key):
        plants, keys, _ = L.draw(key, X.shape[0], sc)
        X, plants, keys = shard_batch((X, plants, keys))
        return jax.vmap(cost)(X, plants, keys)

    root = jax.random.fold_in(jax.random.PRNGKey(seed), 2 * 10**6)  # not the gradient run's keys, not held-out
    history = []
    for g in range(gens):
        X = np.stack([opt.ask() for _ in range(pop)])
        c = np.asarray(population_cost(jnp.asarray(X), jax.random.fold_in(root, g)))
        c = np.where(np.isfinite(c), c, L.DIVERGED_COST)
        opt.tell(list(zip(X, c)))
        history.append({"generation": g, "rollouts": (g + 1) * pop, "mean_cost": float(c.mean()), "best_cost": float(c.min())})
        log(f"cma-es gen {g + 1:3d}/{gens}  population {pop}  mean cost {c.mean():.5g}  best {c.min():.5g}")
    return unflatten(jnp.asarray(opt.mean)), history
