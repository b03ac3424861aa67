"""The tuner: its gradient against finite differences, recovery of known-optimal gains on a toy
plant (closed-form LQR), step rejection, and resumption giving the uninterrupted result."""
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import config as C
from tuning import loss as L
from marse_jax.cli import tune as T

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---- the gradient of the tuning loss against central finite differences ---------------------------


def test_loss_gradient_matches_central_differences():
    """Every tuned parameter (7 gains x 7 joints), float64, 30 ms sampled-data rollouts at 1 kHz with
    the tanh boundary layer, noise on, two plant draws. The plant's own non-smooth parts (Coulomb
    sign, backlash play, saturation) are made smooth or removed here: a finite difference across a
    kink is not a reference for anything."""
    cfg = C.validate_tuning({"scenario": {"duration": 0.03}, "train": {"seeds": 2}})
    sc = L.make_scenario(cfg)
    robot = sc.robot._replace(backlash=jnp.zeros(7), torque_limit=jnp.full(7, jnp.inf))
    # Start 0.5 rad off the reference (q0 = 0): on the reference every gain's gradient over 30 ms
    # is tiny (K_i's ~1e-6), and a finite difference of it measures rounding, not the derivative.
    sc = sc._replace(robot=robot, loop=sc.loop._replace(friction_smooth=0.05), q0=jnp.zeros(7))
    _, table = C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))
    base = mj.make_gains(**table)
    theta = L.to_theta(base, cfg["train"]["tune"], per_joint=True)
    plants, keys, _ = L.draw(jax.random.PRNGKey(3), 2, sc)
    phi = jnp.asarray(0.2)

    def f(th):
        return L.batch_loss(th, base, plants, keys, phi, sc)[0]

    grad = jax.jit(jax.grad(f))(theta)
    vec, unflatten = _flatten(theta)
    fv = jax.jit(jax.vmap(lambda v: f(unflatten(v))))

    def central(eps):
        E = np.eye(vec.size) * eps
        return (np.asarray(fv(jnp.asarray(vec + E))) - np.asarray(fv(jnp.asarray(vec - E)))) / (2 * eps)

    # Step choice: the loss carries rounding noise of ~1e-12 relative through 30 closed-loop steps,
    # so a central difference's error grows as 1/eps below eps ~ 1e-3 (measured: 2e-6, 1.6e-5,
    # 1.2e-4, 1.5e-3 relative at eps = 1e-3 ... 1e-6 for the K_i block). Richardson extrapolation
    # of eps = 2e-3 and 1e-3 removes the O(eps^2) truncation term at a step where rounding is small.
    fd = unflatten(jnp.asarray((4 * central(1e-3) - central(2e-3)) / 3))
    for k in theta:
        g, r = np.asarray(grad[k]), np.asarray(fd[k])
        assert np.linalg.norm(r) > 0, k
        rel = np.linalg.norm(g - r) / np.linalg.norm(r)
        assert rel <= 1e-5, f"{k}: relative error {rel:.2e}\n{g}\n{r}"


def _flatten(theta):
    names = sorted(theta)
    vec = np.concatenate([np.ravel(np.asarray(theta[k])) for k in names])

    def unflatten(v):
        return {k: v[7 * i:7 * (i + 1)] for i, k in enumerate(names)}

    return vec, unflatten


# ---- a toy plant whose optimal gains are known in closed form ------------------------------------

R_WEIGHT = 0.01


def _lqr_toy(base):
    """Double integrator x'' = u under u = -kp x - kd x', cost J = int_0^15 (x^2 + r u^2) dt summed
    over x0 = (1, 0) and (0, 1) (= trace P(K)). The LQR gain minimises it over every linear
    state feedback: kp = 1/sqrt(r), kd = sqrt(2 kp) (algebraic Riccati equation of the double
    integrator with Q = diag(1, 0), R = r). RK4 at 10 ms; the closed loop settles in ~2 s."""

    def cost(theta):
        g = L.from_theta(theta, base)
        kp, kd = g.kp[0], g.kd[0]
        A = jnp.array([[0.0, 1.0], [-kp, -kd]])

        def f(z):
            u = -(kp * z[0] + kd * z[1])
            return jnp.concatenate([A @ z[:2], jnp.stack([z[0] ** 2 + R_WEIGHT * u**2])])

        def body(z, _):
            h = 0.01
            k1 = f(z)
            k2 = f(z + h / 2 * k1)
            k3 = f(z + h / 2 * k2)
            k4 = f(z + h * k3)
            return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

        J = 0.0
        for x0 in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]):
            z, _ = jax.lax.scan(body, jnp.array(x0), None, length=1500)
            J = J + z[2]
        return J

    def value_and_grad(theta, key, phi):
        v, g = jax.value_and_grad(cost)(theta)
        return (v, (v[None], jnp.array(0))), g

    return value_and_grad


TOY_INIT = dict(kp=2.0, ki=0.0, kd=1.0, mu=0.5, alpha=0.0, lam=0.0, ks=0.0)


def _toy_tuner(steps=150, vg=None, evaluate=None, **train):
    """The tuner on the toy plant: an objective over theta = (log kp, log kd). ``evaluate``: the
    validation cost (theta, key, n) -> (n,) (default: none, validation off)."""
    cfg = C.validate_tuning({"train": {"steps": steps, "learning_rate": 0.1, "tune": ["kp", "kd"], "per_joint": False,
                                       "validation_draws": 0 if evaluate is None else 4, **train}})
    base = mj.make_gains(**TOY_INIT)
    vg = vg or _lqr_toy(base)
    as_dict = lambda v: {"kp": v[0], "kd": v[1]}

    def loss_and_aux(v, key, phi):  # the toy's value_and_grad, as the tuner differentiates it
        @jax.custom_vjp
        def f(v):
            return vg(as_dict(v), key, phi)[0]

        def fwd(v):
            out, g = vg(as_dict(v), key, phi)
            return out, jnp.stack([g["kp"], g["kd"]])

        f.defvjp(fwd, lambda g, ct: (g * ct[0],))
        return f(v)

    theta0 = jnp.stack([jnp.log(base.kp[0]), jnp.log(base.kd[0])])
    gains = lambda v: {k: getattr(L.from_theta(as_dict(v), base), k) for k in ("kp", "ki", "kd", "mu", "alpha", "lam", "ks")}
    obj = types.SimpleNamespace(theta0=theta0, loss_and_aux=loss_and_aux, gains=gains, evaluate=evaluate)
    return T.Tuner(cfg, obj)


def _toy_cost(theta):
    """The toy's closed-loop cost J(theta) itself (what its gradient descends), as a validation cost."""
    base = mj.make_gains(**TOY_INIT)
    vg = _lqr_toy(base)
    return vg({"kp": theta[0], "kd": theta[1]}, None, None)[0][0]


class FakeClock:
    """A clock that only ``advance`` moves: a run's time budget without timing anything."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def advance(self, dt):
        self.t += dt


def _timed(tuner, clock, step_s, validate_s):
    """The tuner with each step taking ``step_s`` and each validation ``validate_s`` on ``clock``."""
    step, validate = tuner.step, tuner.validate

    def timed_step(state, progress=None):
        clock.advance(step_s)
        return step(state, progress)

    def timed_validate(state, k):
        clock.advance(validate_s)
        return validate(state, k)

    tuner.step, tuner.validate = timed_step, timed_validate
    return tuner


def test_the_run_returns_the_best_validated_iterate_and_never_worse_than_the_start():
    """Validation (train.validation_draws): the start and every validate_every-th iterate are scored
    and the lowest is returned. With the toy's own cost as the validation cost the returned gains are
    the argmin over the scored iterates, recomputed here from the logged ones; with a validation cost
    that every step makes worse (the training gradient points uphill on it) the start is returned."""
    good = lambda th, key, n: jnp.full((n,), _toy_cost(th))
    tuner = _toy_tuner(steps=40, evaluate=good, validate_every=7)
    state = tuner.run(tuner.init_state(), clock=FakeClock())
    steps = [v["step"] for v in state["validations"]]
    assert steps == [0, 7, 14, 21, 28, 35, 40], steps
    costs = [v["cost"] for v in state["validations"]]
    assert costs[-1] < 0.5 * costs[0]  # the toy descends
    assert state["best"]["step"] == steps[int(np.argmin(costs))]
    np.testing.assert_allclose(float(_toy_cost(tuner.result(state))), min(costs), rtol=1e-12)
    uphill = lambda th, key, n: jnp.full((n,), -_toy_cost(th))  # every descent step raises it
    tuner = _toy_tuner(steps=20, evaluate=uphill, validate_every=5)
    state = tuner.run(tuner.init_state(), clock=FakeClock())
    assert state["best"]["step"] == 0
    np.testing.assert_array_equal(np.asarray(tuner.result(state)), np.asarray(tuner.theta0))
    assert not np.array_equal(np.asarray(state["theta"]), np.asarray(tuner.theta0))  # it did move


def test_a_time_budget_stops_the_run_and_completes_the_schedule():
    """train.time_budget_s: the run stops before a step that would pass the budget (its clock counts
    every step, validation and the compile before it) and its schedule follows the budget spent: the
    learning rate and the boundary layer reach their ends by the last step although train.steps is
    far off. On a fake clock: 10 s of compile before the run, 1 s a step, 2 s a validation (the start,
    every 5th iterate and the last), a budget of 60 s: the start's validation ends at 12 s, six blocks
    of 5 steps and a validation (7 s each) at 54 s, four more steps at 58 s; a fifth would be due a
    validation (1 + 2 s) and leave none for the last one, so the run stops and validates: 60 s."""
    good = lambda th, key, n: jnp.full((n,), _toy_cost(th))
    tuner = _toy_tuner(steps=100000, evaluate=good, validate_every=5, time_budget_s=60.0, phi_start=0.5, phi_end=0.02)
    clock = FakeClock()
    clock.advance(10.0)
    tuner = _timed(tuner, clock, 1.0, 2.0)
    state = tuner.run(tuner.init_state(), t_start=0.0, clock=clock)
    assert state["elapsed_s"] <= 60.0
    assert state["elapsed_s"] + 1.0 + 2.0 > 60.0  # one more step and its validation would not have fitted
    assert state["step"] == 34, state["step"]
    assert state["elapsed_s"] == 60.0
    h = state["history"]
    assert h[-1]["progress"] > 0.9 and h[0]["progress"] < 0.3, (h[0]["progress"], h[-1]["progress"])
    assert all(a["progress"] <= b["progress"] for a, b in zip(h, h[1:]))
    lr0 = tuner.cfg["train"]["learning_rate"]
    np.testing.assert_allclose(h[-1]["phi"], 0.5 * 0.04 ** h[-1]["progress"], rtol=1e-12)
    assert h[-1]["learning_rate"] < 0.2 * lr0 < h[0]["learning_rate"]
    assert state["validations"][-1]["step"] == state["step"]  # the last iterate is scored too


def _run(tuner, state, until):
    while state["step"] < until:
        state, _ = tuner.step(state)
    return state


def test_tuner_recovers_lqr_gains_on_a_toy_plant():
    tuner = _toy_tuner()
    state = _run(tuner, tuner.init_state(), tuner.steps)
    g = tuner.gains(state)
    kp_star = 1 / np.sqrt(R_WEIGHT)
    kd_star = np.sqrt(2 * kp_star)
    np.testing.assert_allclose(float(g["kp"][0]), kp_star, rtol=0.01)
    np.testing.assert_allclose(float(g["kd"][0]), kd_star, rtol=0.01)
    h = state["history"]
    assert h[-1]["loss"] < 0.5 * h[0]["loss"]
    # Untuned gains stay where they were.
    np.testing.assert_array_equal(np.asarray(g["ki"]), 0.0)


def test_a_step_with_nan_or_divergence_is_rejected_not_applied():
    base = mj.make_gains(**TOY_INIT)
    good = _lqr_toy(base)

    def flaky(theta, key, phi):
        (v, aux), g = good(theta, key, phi)
        bad_step = (jnp.abs(phi - tuner.phi(2)) < 1e-12)  # step 2: NaN gradient
        div_step = (jnp.abs(phi - tuner.phi(4)) < 1e-12)  # step 4: a diverged rollout
        g = jax.tree.map(lambda x: jnp.where(bad_step, jnp.nan, x), g)
        return (v, (aux[0], jnp.where(div_step, 1, 0))), g

    tuner = _toy_tuner(steps=6, vg=flaky)
    state = tuner.init_state()
    thetas = []
    for _ in range(6):
        state, rec = tuner.step(state)
        thetas.append(np.asarray(state["theta"]))
    acc = [r["accepted"] for r in state["history"]]
    assert acc == [True, True, False, True, False, True]
    # rejected at the iterate after step 1: back to the last iterate whose rollouts were fine (after step 0)
    np.testing.assert_array_equal(thetas[2], thetas[0])
    np.testing.assert_array_equal(thetas[4], thetas[0])
    assert not np.array_equal(thetas[3], thetas[0])
    assert np.all(np.isfinite(thetas[5]))
    assert state["lr_scale"] == 0.25


def test_a_diverging_region_is_left_not_stayed_in():
    """The toy's rollouts diverge where log kp > 1.2 (kp > 3.3; the optimum kp = 10 lies inside):
    the tuner steps in, is rejected, goes back to the last iterate that did not diverge, and goes on
    with accepted steps from there at a smaller step. Its iterate at the end does not diverge
    (staying on the rejected iterate rejects every later step and ends inside the region)."""
    base = mj.make_gains(**TOY_INIT)
    good = _lqr_toy(base)
    LIMIT = 1.2

    def walled(theta, key, phi):
        (v, aux), g = good(theta, key, phi)
        return (v, (aux[0], jnp.where(theta["kp"] > LIMIT, 1, 0))), g

    tuner = _toy_tuner(steps=40, vg=walled)
    state = _run(tuner, tuner.init_state(), 40)
    acc = [r["accepted"] for r in state["history"]]
    first = acc.index(False)
    assert sum(acc[first:]) >= 5, acc  # steps are accepted again after the first rejection
    anchor = float(state["anchor"][0][0])  # the last iterate whose rollouts did not diverge
    assert 1.0 < anchor <= LIMIT, anchor  # close to the wall, not back at the start (log 2 = 0.69)
    assert float(state["theta"][0]) < LIMIT + 1e-3, state["theta"]  # the halved steps end at the wall


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    full = _toy_tuner(steps=12)
    s_full = _run(full, full.init_state(), 12)
    first = _toy_tuner(steps=12)
    s_half = _run(first, first.init_state(), 5)
    ck = str(tmp_path / "g.toml.ckpt.npz")
    T.save_checkpoint(ck, first, s_half, "fp")
    second = _toy_tuner(steps=12)  # a new process would build a new tuner
    s_res = _run(second, T.load_checkpoint(ck, second, "fp"), 12)
    np.testing.assert_array_equal(np.asarray(s_res["theta"]), np.asarray(s_full["theta"]))
    assert [r["loss"] for r in s_res["history"]] == [r["loss"] for r in s_full["history"]]
    with pytest.raises(C.ConfigError, match="another config"):
        T.load_checkpoint(ck, second, "other")


def test_cli_interrupted_and_resumed_writes_the_uninterrupted_gains(tmp_path, monkeypatch, capsys):
    """marse-tune itself: killed after step 2 of 4, then --resume, gives the same gain file as a
    run that was never interrupted (PID on 20 ms rollouts, to keep the compile short)."""
    init = tmp_path / "init.toml"
    init.write_text('controller = "PID"\n[gains]\nkp = 20.0\nki = 2.0\nkd = 1.0\nmu = 1.0\nalpha = 0.0\nlam = 0.0\nks = 0.0\n')
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'[scenario]\ncontroller = "PID"\nduration = 0.02\n[train]\ninit = "{init}"\nsteps = 4\nseeds = 2\n'
                   'tune = ["kp", "kd"]\n')
    a, b = tmp_path / "a" / "g.toml", tmp_path / "b" / "g.toml"
    T.main(["--config", str(cfg), "--out", str(a), "--no-report",])

    real_step = T.Tuner.step

    def dying_step(self, state, progress=None):
        if state["step"] == 2:
            raise KeyboardInterrupt
        return real_step(self, state, progress)

    monkeypatch.setattr(T.Tuner, "step", dying_step)
    with pytest.raises(SystemExit) as exc:  # Ctrl-C: where the checkpoint is and how to resume, no traceback
        T.main(["--config", str(cfg), "--out", str(b), "--no-report",])
    assert exc.value.code == 130
    err = capsys.readouterr().err
    ck = str(b) + ".ckpt.npz"
    assert ck in err and f"--out {b} --no-report --resume" in err
    assert not b.exists()  # only the checkpoint, no half-written gain file
    monkeypatch.setattr(T.Tuner, "step", real_step)
    # an edited initial gain file does not resume from the old run's checkpoint
    init.write_text(init.read_text().replace("kp = 20.0", "kp = 21.0"))
    with pytest.raises(SystemExit) as exc:
        T.main(["--config", str(cfg), "--out", str(b), "--no-report", "--resume"])
    assert exc.value.code == 2 and "initial gains" in capsys.readouterr().err
    init.write_text(init.read_text().replace("kp = 21.0", "kp = 20.0"))
    # a truncated checkpoint is reported as such
    good = open(ck, "rb").read()
    open(ck, "wb").write(good[: len(good) // 2])
    with pytest.raises(SystemExit) as exc:
        T.main(["--config", str(cfg), "--out", str(b), "--no-report", "--resume"])
    assert exc.value.code == 2 and "corrupt or truncated" in capsys.readouterr().err
    open(ck, "wb").write(good)
    T.main(["--config", str(cfg), "--out", str(b), "--no-report", "--resume"])
    assert a.read_text() == b.read_text()
    assert not os.path.exists(ck)  # removed after the successful run
    assert sorted(os.listdir(b.parent)) == ["g.loss.png", "g.report.json", "g.report.md", "g.toml"]  # no temporaries left


_SHARDED_SCRIPT = r"""
import jax, jax.numpy as jnp, json
from jax.flatten_util import ravel_pytree
jax.config.update("jax_enable_x64", True)
import marse_jax as mj
from marse_jax import sharding
from marse_jax import config as C
from tuning import loss as L
_, table = C.load_gain_file("configs/tune_init.toml")
base = mj.make_gains(**table)
cfg = C.validate_tuning({"scenario": {"duration": 0.1}, "train": {"seeds": 4}})
sc = L.make_scenario(cfg)
theta = L.to_theta(base, cfg["train"]["tune"], True)
plants, keys, _ = L.draw(jax.random.PRNGKey(0), 4, sc)
phi = jnp.asarray(0.1)
def loss(th, mesh):
    f = lambda c, p, k: L.rollout_cost(c[0], p, k, sc, c[1])[0]
    return jnp.mean(sharding.vmap_sharded(f, plants, keys, consts=(L.from_theta(th, base), phi), mesh=mesh))
four, one = sharding.batch_mesh(), sharding.batch_mesh(jax.devices()[:1])
v, g = jax.jit(jax.value_and_grad(lambda th: loss(th, four)))(theta)
f4 = jax.jit(lambda th: loss(th, four))
f1 = jax.jit(lambda th: loss(th, one))
flat, unflat = ravel_pytree(theta)
d = jax.random.normal(jax.random.PRNGKey(1), flat.shape)  # a random direction in every tuned parameter
h = 1e-5
print(json.dumps({"devices": jax.device_count(), "backend": sc.backend.name, "v4": float(v), "f4": float(f4(theta)),
                  "f1": float(f1(theta)), "dg": float(ravel_pytree(g)[0] @ d), "gmax": float(jnp.abs(ravel_pytree(g)[0]).max()),
                  "fd": float((f4(unflat(flat + h * d)) - f4(unflat(flat - h * d))) / (2 * h))}))
"""


def test_loss_and_gradient_sharded_over_4_host_devices_equal_one_device():
    """vmap_sharded (each device its slice of the batch: what batch_loss and the evaluator use), here
    with the compiled (ffi) model on 4 forced devices: the loss equals the one-device loss, and the
    gradient through the sharded map equals the central difference of the sharded loss along a
    random direction (one compiled gradient; a one-device gradient as the reference cost ~27 s more)."""
    import json
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"  # and conftest's codegen flags
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["backend"] == "ffi"
    np.testing.assert_allclose(out["f4"], out["f1"], rtol=1e-12)
    np.testing.assert_allclose(out["v4"], out["f1"], rtol=1e-12)
    assert out["gmax"] > 0 and abs(out["dg"]) > 1e-6  # a gradient, not zeros
    np.testing.assert_allclose(out["dg"], out["fd"], rtol=1e-6)


@pytest.mark.slow  # ~40 s in Pallas' interpreter; the adjoint kernels' FD test (test_pallas_plant) is in the default suite
def test_loss_gradient_on_the_pallas_kernels_equals_native():
    """The tuning gradient with the plant and the model term as Pallas kernels (their adjoint
    kernels; the drawn plants' parameters are operands that carry no derivative, so the adjoint
    kernel computes the state's cotangents only) equals the XLA loop's, which the test above
    holds to central differences."""
    cfg = C.validate_tuning({"scenario": {"duration": 0.02, "substeps": 1, "integrator": "euler"}, "train": {"seeds": 2}})
    sc = L.make_scenario(cfg)
    sc = sc._replace(loop=sc.loop._replace(friction_smooth=0.05), q0=jnp.zeros(7))
    _, table = C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))
    base = mj.make_gains(**table)
    theta = L.to_theta(base, cfg["train"]["tune"], per_joint=True)
    plants, keys, _ = L.draw(jax.random.PRNGKey(3), 2, sc)
    vg = lambda be: jax.jit(jax.value_and_grad(lambda th: L.batch_loss(th, base, plants, keys, jnp.asarray(0.2), sc._replace(backend=be))[0]))(theta)
    (va, ga), (vb, gb) = vg("native"), vg("pallas")
    np.testing.assert_allclose(vb, va, rtol=1e-12)
    for k in theta:
        np.testing.assert_allclose(gb[k], ga[k], rtol=1e-9, atol=1e-12 * float(jnp.abs(ga[k]).max()), err_msg=k)
        assert float(jnp.abs(ga[k]).max()) > 0, k



@pytest.mark.slow  # ~1 min in Pallas' interpreter
def test_pallas_loss_gradient_with_parallel_windows_and_an_annealed_phi_equals_native():
    """configs/gpu.toml's step (the Pallas kernels): parallel gradient windows over the drawn batch,
    phi an argument of the compiled step as marse-tune anneals it. Loss and gradient equal the XLA
    loop's with the windows in sequence."""
    over = {"scenario": {"duration": 0.064, "substeps": 1, "integrator": "euler", "gl_block": 8},
            "train": {"seeds": 2, "grad_window_s": 0.032, "checkpoint_every": 16}}
    _, table = C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))
    base = mj.make_gains(**table)
    out = []
    for be, par in (("native", False), ("pallas", True)):
        cfg = C.validate_tuning({"scenario": {**over["scenario"], "backend": be}, "train": {**over["train"], "parallel_windows": par}})
        sc = L.make_scenario(cfg)
        sc = sc._replace(loop=sc.loop._replace(friction_smooth=0.05), q0=jnp.zeros(7))
        theta = L.to_theta(base, cfg["train"]["tune"], per_joint=True)

        def vg(th, key, phi, sc=sc):  # as tune.Tuner compiles it: the draws made inside
            plants, keys, _ = L.draw(key, 2, sc)
            return jax.value_and_grad(L.batch_loss, has_aux=True)(th, base, plants, keys, phi, sc)

        (v, _), g = jax.jit(vg)(theta, jax.random.PRNGKey(3), jnp.asarray(0.2))
        out.append((v, g))
    (va, ga), (vb, gb) = out
    np.testing.assert_allclose(vb, va, rtol=1e-12)
    for k in ga:
        np.testing.assert_allclose(gb[k], ga[k], rtol=1e-9, atol=1e-12 * float(jnp.abs(ga[k]).max()), err_msg=k)
        assert float(jnp.abs(ga[k]).max()) > 0, k


@pytest.mark.slow  # ~2 min in Pallas' interpreter
def test_cli_runs_the_gpu_config(tmp_path):
    """marse-tune on configs/gpu.toml's settings (the Pallas kernels), shortened: it runs and writes
    finite gains."""
    import tomllib

    text = open(os.path.join(ROOT, "configs", "gpu.toml")).read()
    assert '\nbackend = "pallas"' in text
    cfg = tmp_path / "gpu.toml"
    cfg.write_text(text.replace('init = "configs/tune_init.toml"', f'init = "{os.path.join(ROOT, "configs", "tune_init.toml")}"'))
    out = tmp_path / "g.toml"
    T.main(["--config", str(cfg), "--out", str(out), "--steps", "2", "--seeds", "2", "--duration", "0.256",
            "--grad-window", "0.128", "--no-report"])
    gains = tomllib.loads(out.read_text())["gains"]
    assert all(np.all(np.isfinite(np.asarray(v, float))) for v in gains.values())


def test_float32_costs_equal_float64_to_rounding():
    """scenario.dtype = "float32" (the GPU config's speed option) against the float64 reference on
    the same plant draws and disturbance: each rollout's cost over 0.3 s, exact sign, started on
    the reference's first pose."""
    cfgs = [C.validate_tuning({"scenario": {"duration": 0.3, "integrator": "euler", "substeps": 1, "gl_block": 64, "unroll": 1,
                                            "backend": "native", "dtype": dt}}) for dt in ("float64", "float32")]
    _, table = C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))
    costs = []
    for cfg in cfgs:
        sc = L.make_scenario(cfg)
        g = mj.make_gains(dtype=sc.robot.mass.dtype, **table)
        plants, keys, _ = L.draw(jax.random.PRNGKey(5), 4, sc)
        c, div, tr = jax.jit(jax.vmap(lambda p, k: L.rollout_cost(g, p, k, sc, exact_sign=True)))(plants, keys)
        assert not bool(div.any()) and tr.q.dtype == sc.robot.mass.dtype
        costs.append(np.asarray(c, np.float64))
    np.testing.assert_allclose(costs[1], costs[0], rtol=3e-3)
    assert np.ptp(costs[0]) > 1e-2 * costs[0].mean()  # the draws differ: a float32 run of other draws would fail


@pytest.mark.slow  # ~2 min: two value_and_grad compiles
def test_float32_loss_and_gradient_equal_float64_to_rounding():
    """The same comparison for the tuning loss's value_and_grad (tanh sign, two draws): the float32
    gradient must point where the float64 one does, gain by gain (benchmarks/precision.py gives it
    at 3 and 10 s)."""
    _, table = C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))
    out = {}
    for dt in ("float64", "float32"):
        cfg = C.validate_tuning({"scenario": {"duration": 0.3, "integrator": "euler", "substeps": 1, "gl_block": 64, "unroll": 1,
                                              "backend": "native", "dtype": dt}, "train": {"seeds": 2, "grad_window_s": 0.0}})
        sc = L.make_scenario(cfg)
        base = mj.make_gains(dtype=jnp.dtype(dt), **table)
        theta = L.to_theta(base, cfg["train"]["tune"], cfg["train"]["per_joint"])
        plants, keys, _ = L.draw(jax.random.PRNGKey(0), 2, sc)
        vg = jax.jit(lambda th: jax.value_and_grad(L.batch_loss, has_aux=True)(th, base, plants, keys, jnp.asarray(0.1, dt), sc))
        (loss, (costs, _)), grad = vg(theta)
        out[dt] = float(loss), np.asarray(costs, np.float64), {k: np.asarray(v, np.float64).ravel() for k, v in grad.items()}
    (l64, c64, g64), (l32, c32, g32) = out["float64"], out["float32"]
    a, b = (np.concatenate([g[k] for k in sorted(g64)]) for g in (g64, g32))
    assert abs(l32 - l64) / abs(l64) < 1e-3 and np.max(np.abs(c32 - c64) / np.abs(c64)) < 3e-3, (l32, l64, c32, c64)
    assert np.linalg.norm(a - b) / np.linalg.norm(a) < 1e-2 and a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.9999
    rel = {k: float(np.linalg.norm(g32[k] - g64[k]) / np.linalg.norm(g64[k])) for k in g64}
    assert all(v < 3e-2 for v in rel.values()), rel
