"""The cost of a rollout: what the tuner minimises and every evaluation reports.

Per rollout (time averages over the run T):
    cost = w_tr (1/n) sum_j mean_t e_j^2 / s_j^2          tracking (n joints): each joint's ISE in units of its scale s_j
           + w_tv sum_j TV(u_j) / T                       chattering: total variation of the torque per second
           + w_u mean_t sum_j u_j^2                       effort (off by default: mostly the torque that holds the arm)
           + w_ws mean_t sum_j (max(0, q_j - q_max,j)^2 + max(0, q_min,j - q_j)^2)   workspace (Table 1)
With s_j the default start's held-out RMSE per joint (``loss.tracking_scale``), the tracking term is
about 1 at the default start and a joint counts by its error relative to what that start achieves,
so that joint 2 (the shoulder, which carries the arm) does not swamp the rest.
A diverged rollout costs DIVERGED_COST. A batch's loss is the mean cost, or with ``risk_fraction``
f > 0 the mean of the worst ceil(f n) costs (a CVaR-like risk-averse aggregate).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

DIVERGED_COST = 1e3
TERMS = ("tracking", "effort", "chattering", "workspace")  # cost_terms' order


class Cost(NamedTuple):
    """The weights of the cost (module docstring): the ``[loss]`` table."""

    weights: tuple = (1.0, 0.0, 1e-4, 100.0)  # (tracking, effort, chattering, workspace)
    tracking_scale: tuple = (0.0023, 0.082, 0.0046, 0.034, 0.0069, 0.0068, 0.0062)  # (n,) rad: the RMSE per joint that counts 1 (the ETS-MARSE default)
    risk_fraction: float = 0.0
    switching_chattering: bool = False  # training: add the chattering of the exact sign the boundary layer hides (tuning.loss)


def make_cost(loss: dict, train: dict | None = None) -> Cost:
    """The Cost of a validated ``[loss]`` table (and ``[train]``'s switching_chattering)."""
    return Cost(weights=(loss["tracking_weight"], loss["effort_weight"], loss["chattering_weight"], loss["workspace_weight"]),
                tracking_scale=tuple(loss["tracking_scale"]), risk_fraction=loss["risk_fraction"],
                switching_chattering=bool((train or {}).get("switching_chattering", False)))


def cost_terms(tr, plant, cost: Cost, duration: float):
    """The weighted terms of a rollout's cost (module docstring), in the order of TERMS: tracking
    (each joint's ISE over its scale squared, averaged over joints), effort, chattering (total
    variation of u per second), workspace violation."""
    w_tr, w_u, w_tv, w_ws = cost.weights
    scale = jnp.asarray(cost.tracking_scale, tr.e.dtype)
    tracking = jnp.mean(jnp.mean(tr.e**2, axis=0) / scale**2)
    effort = jnp.mean(jnp.sum(tr.u**2, axis=1))
    tv = jnp.sum(jnp.abs(jnp.diff(tr.u, axis=0))) / duration
    over = jnp.maximum(tr.q - plant.q_max, 0.0) ** 2 + jnp.maximum(plant.q_min - tr.q, 0.0) ** 2
    ws = jnp.mean(jnp.sum(over, axis=1))
    return w_tr * tracking, w_u * effort, w_tv * tv, w_ws * ws


def aggregate(costs, risk_fraction: float):
    """A batch's loss: the mean cost, or the mean of the worst ceil(f n) (module docstring)."""
    if risk_fraction <= 0:
        return jnp.mean(costs)
    k = max(1, math.ceil(risk_fraction * costs.shape[0]))
    return jnp.mean(jax.lax.top_k(costs, k)[0])
