"""The gradient tuner: Adam on an objective's training loss, the boundary layer annealed, the start and
the validated iterates scored on validation draws and the best returned; its state checkpointed
(``marse-tune``, marse_jax/cli/tune.py, is the command; docs/tuning.md the method).
"""
from __future__ import annotations

import copy
import io
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec

from marse_jax import streams
from marse_jax.config import ConfigError, atomic_write
from marse_jax.sharding import batch_mesh


MAX_STEPS = 100000  # the steps of a run with a time budget: as many as fit (train.steps is for runs without one)


class Tuner:
    """The optimisation state and its step, as pure functions compiled once, and the run that
    returns the best of the start and the iterates by the validation cost.

    Minimises ``objective`` (tuning/objective.py: ``theta0``, ``loss_and_aux(theta, key, phi) ->
    (loss, (costs, n_diverged))``, ``evaluate(theta, key, n)``, ``gains``) by Adam on fresh training
    draws every step; a toy objective (the tests' closed-form plant) runs through the same optimiser,
    schedule, annealing, step rejection and selection. A step whose training rollouts diverge is
    rejected: the iterate goes back to the last one whose rollouts did not (the anchor), at half the
    learning rate -- staying on the diverging iterate would reject every later step too.

    The schedule follows the run's progress p in [0, 1]: the step's share of ``train.steps`` or,
    with ``train.time_budget_s``, the share of the budget spent (compile included), whichever is
    further: the learning rate decays from ``learning_rate`` to a tenth of it on a cosine, the
    boundary layer phi shrinks geometrically from ``phi_start`` to ``phi_end``.

    Validation (``train.validation_draws`` > 0): the start and every ``train.validate_every``-th
    iterate, and the last, are scored on the same validation draws -- disjoint from the training
    and held-out ones -- with the controller's exact sign and the exact plant (float64), and the
    lowest is returned (:meth:`result`): the tuner never returns gains worse than its start on
    those draws."""

    def __init__(self, cfg, objective, validation_key=None):
        self.cfg, self.objective = cfg, objective
        t = cfg["train"]
        self.theta0 = objective.theta0
        self.budget_s = t["time_budget_s"]
        self.steps = t["steps"] if not self.budget_s else MAX_STEPS  # with a time budget, the budget decides
        self.n_val, self.validate_every = t["validation_draws"], t["validate_every"]
        self.opt = optax.chain(optax.clip_by_global_norm(t["clip_norm"]), optax.scale_by_adam(eps=t["adam_eps"]))
        self.key = jax.random.PRNGKey(t["seed"])  # training step k: fold_in(this, k) (marse_jax.streams.training_key)
        self.validation_key = streams.key("validation", t["seed"]) if validation_key is None else validation_key
        value_and_grad = jax.value_and_grad(objective.loss_and_aux, has_aux=True)
        self._vg = jax.jit(value_and_grad)  # the gradient alone (benchmarks time it apart from the step)

        self._replicated = NamedSharding(batch_mesh(), PartitionSpec())

        def train_step(theta, opt, key, k, phi, lr):
            """One step as one compiled program: the gradient at the step's key, the update, and
            the acceptance test applied on the device (a rejected step returns theta and the
            optimiser state unchanged). Eager, the norm, the test and the update were ~40 small
            dispatches, ~3 ms a step on a 2-core CPU host, while a GPU waits (benchmarks/step_overhead.py)."""
            (loss, (costs, ndiv)), grad = value_and_grad(theta, jax.random.fold_in(key, k), phi)
            gnorm = optax.tree.norm(grad)
            ok = jnp.isfinite(loss) & jnp.isfinite(gnorm) & (ndiv == 0)
            upd, opt1 = self.opt.update(grad, opt, theta)
            theta1 = jax.tree.map(lambda x, u: x - lr * u, theta, upd)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
            return keep(theta1, theta), keep(opt1, opt), (loss, gnorm, ndiv, ok)

        self._train = jax.jit(train_step)
        self._validate = None
        if self.n_val:
            n, key = self.n_val, self.validation_key
            self._validate = jax.jit(lambda theta: jnp.mean(objective.evaluate(theta, key, n)))

    def _args(self, state, progress):
        k = state["step"]
        lr, phi = self.schedule(progress)
        # One placement for theta at every step (replicated over the devices): the first theta and
        # the step's outputs would otherwise differ in sharding, and each change recompiles.
        theta, opt, key = jax.device_put((state["theta"], state["opt"], self.key), self._replicated)
        return theta, opt, key, jnp.asarray(k, jnp.uint32), jnp.asarray(phi), jnp.asarray(lr * state["lr_scale"])

    def reseeded(self, seed: int, validation_key=None) -> "Tuner":
        """This tuner with the training draws of ``train.seed = seed`` (and, if given, other
        validation draws), sharing its compiled step (the keys are arguments of the step, not
        constants of it)."""
        other = copy.copy(self)
        other.key = jax.random.PRNGKey(seed)
        other.cfg = {**self.cfg, "train": {**self.cfg["train"], "seed": seed}}
        if validation_key is not None and self.n_val:
            other.validation_key = validation_key
            other._validate = jax.jit(lambda theta: jnp.mean(self.objective.evaluate(theta, validation_key, self.n_val)))
        return other

    def compile(self, state) -> int:
        """Compile the step (and the validation) ahead of time -- the first step's compile, not an
        extra one -- and return XLA's estimate of the bytes the step needs: arguments, outputs and
        temporaries, on every device."""
        compiled = self._train.lower(*self._args(state, 0.0)).compile()
        self._train = compiled
        if self._validate is not None and not hasattr(self._validate, "memory_analysis"):
            self._validate = self._validate.lower(state["theta"]).compile()
        m = compiled.memory_analysis()
        if m is None:
            return 0
        per_device = m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes
        return per_device * (jax.local_device_count() if jax.default_backend() == "cpu" else 1)

    def schedule(self, progress):
        """(learning rate, boundary layer phi) at progress p in [0, 1] (class docstring)."""
        t = self.cfg["train"]
        p = min(max(float(progress), 0.0), 1.0)
        lr = t["learning_rate"] * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * p)))
        return lr, t["phi_start"] * (t["phi_end"] / t["phi_start"]) ** p

    def phi(self, step):
        """The boundary layer at step ``step`` of a run without a time budget."""
        return self.schedule(step / max(1, self.steps - 1))[1]

    def init_state(self):
        return {"theta": self.theta0, "opt": self.opt.init(self.theta0), "step": 0, "lr_scale": 1.0,
                "history": [], "elapsed_s": 0.0, "best": None}

    def step(self, state, progress=None):
        """One step at ``progress`` (default: the step's share of train.steps)."""
        k = state["step"]
        p = k / max(1, self.steps - 1) if progress is None else progress
        theta, opt, out = self._train(*self._args(state, p))
        loss, gnorm, ndiv, ok = jax.device_get(out)  # the one wait for the device per step
        ok = bool(ok)
        lr, phi = self.schedule(p)
        rec = {"step": k, "loss": float(loss), "grad_norm": float(gnorm), "diverged": int(ndiv), "accepted": ok,
               "phi": phi, "learning_rate": lr * state["lr_scale"], "progress": p}
        if ok:  # the rollouts at state's theta were fine: it becomes the anchor, the update the iterate
            state = {**state, "theta": theta, "opt": opt, "anchor": (state["theta"], state["opt"])}
        else:  # the iterate diverges: back to the last one whose rollouts did not, at half the step
            back_theta, back_opt = state.get("anchor") or (state["theta"], state["opt"])
            state = {**state, "theta": back_theta, "opt": back_opt, "lr_scale": state["lr_scale"] * 0.5}
        state["history"] = state["history"] + [rec]
        state["step"] = k + 1
        return state, rec

    def validate(self, state, step):
        """``state`` with its iterate scored on the validation draws and kept as the best if it is
        the lowest so far (``step``: the steps it has taken; 0 is the start)."""
        if self._validate is None:
            return state
        cost = float(self._validate(jax.device_put(state["theta"], self._replicated)))
        vals = state.get("validations", []) + [{"step": step, "cost": cost}]
        state = {**state, "validations": vals}
        best = state["best"]
        if best is None or cost < best["validation"]:
            state["best"] = {"step": step, "validation": cost, "theta": state["theta"]}
        return state

    def result(self, state):
        """The parameters the run returns: the best validated ones, or the last iterate without validation."""
        return state["theta"] if state["best"] is None else state["best"]["theta"]

    def gains(self, state) -> dict:
        """The gains the run returns (:meth:`result`): {name: (7,) array}."""
        return self.objective.gains(self.result(state))

    def run(self, state, t_start=None, on_step=None, save=None, clock=time.perf_counter):
        """Steps until ``train.steps`` or the time budget, validating as the class docstring says;
        returns the final state. ``t_start``: the run's start on ``clock`` (its compile counted in
        the budget; default: now, less the state's elapsed time); ``on_step(state, rec)`` after each
        step; ``save(state)`` may checkpoint."""
        t_start = clock() - state["elapsed_s"] if t_start is None else t_start
        elapsed = lambda: clock() - t_start
        dt_step = dt_val = 0.0
        if state["step"] == 0 and state["best"] is None:
            t0 = clock()
            state = self.validate(state, 0)
            dt_val = clock() - t0
        while state["step"] < self.steps:
            # what the next step needs: itself, its validation if it is due one, and the last validation
            need = dt_step + dt_val * (1 + ((state["step"] + 1) % self.validate_every == 0))
            if self.budget_s and elapsed() + need > self.budget_s:
                break  # the next step would not fit in the budget
            p = state["step"] / max(1, self.steps - 1)
            if self.budget_s:
                p = max(p, (elapsed() + need) / self.budget_s)
            t0 = clock()
            state, rec = self.step(state, min(p, 1.0))
            dt_step = clock() - t0
            if self.n_val and state["step"] % self.validate_every == 0 and state["step"] < self.steps:
                t0 = clock()
                state = self.validate(state, state["step"])
                dt_val = clock() - t0
            state["elapsed_s"] = elapsed()
            if on_step is not None:
                on_step(state, rec)
            if save is not None:
                save(state)
        last = state.get("validations", [{}])[-1].get("step")
        if self.n_val and last != state["step"]:
            state = self.validate(state, state["step"])
        state["elapsed_s"] = elapsed()
        return state


# ---- checkpoints ---------------------------------------------------------------------------------


def save_checkpoint(path, tuner, state, fingerprint):
    best = state["best"]
    anchor = state.get("anchor") or (state["theta"], state["opt"])
    leaves = jax.tree.leaves((state["theta"], state["opt"], state["theta"] if best is None else best["theta"], *anchor))
    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(x) for x in leaves],
             meta=np.array(json.dumps({"step": state["step"], "lr_scale": state["lr_scale"], "history": state["history"],
                                       "elapsed_s": state["elapsed_s"], "validations": state.get("validations", []),
                                       "best": None if best is None else {k: best[k] for k in ("step", "validation")},
                                       "fingerprint": fingerprint})))
    atomic_write(path, buf.getvalue(), mode="wb")


def load_checkpoint(path, tuner, fingerprint):
    if not os.path.exists(path):
        raise ConfigError(f"--resume: no checkpoint {path!r}; run without --resume first")
    template = tuner.init_state()
    treedef = jax.tree.structure((template["theta"], template["opt"], template["theta"], template["theta"], template["opt"]))
    try:
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        leaves = [jnp.asarray(z[f"arr_{i}"]) for i in range(treedef.num_leaves)]
    except Exception as exc:  # a truncated or corrupt file: zip, EOF, key or JSON errors
        raise ConfigError(f"--resume: the checkpoint {path} is corrupt or truncated ({type(exc).__name__}); "
                          "remove it and run without --resume") from None
    if meta.get("fingerprint") != fingerprint:
        raise ConfigError(f"--resume: {path} was written for another config or other initial gains; remove it or run without --resume")
    theta, opt, best_theta, anchor_theta, anchor_opt = jax.tree.unflatten(treedef, leaves)
    best = None if meta["best"] is None else {**meta["best"], "theta": best_theta}
    return {"theta": theta, "opt": opt, "step": meta["step"], "lr_scale": meta["lr_scale"], "history": meta["history"],
            "elapsed_s": meta["elapsed_s"], "validations": meta["validations"], "best": best, "anchor": (anchor_theta, anchor_opt)}
