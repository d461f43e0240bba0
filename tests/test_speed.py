"""The speed devices of the compiled loop change no result (``jaxvs._speed``,
benchmarks/README.md): the float32 sine/cosine, the one-kernel fusion points and the batch
tiles."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs._speed import fastmath, fusion as _fusion
from jaxvs.sim import closed_loop, digital, rollout
from jaxvs.model import two_link
from jaxvs.model.planar import model as planar_model
from jaxvs.model.features import centred_pattern


def test_sincos_float32_accuracy():
    """Against float64 NumPy over |x| <= 100 rad (joint angles and the object's phase over
    long runs stay far inside): at most 1.2e-7 absolute, i.e. within 2 ulp of 1 (float32
    eps is 1.19e-7) and as close as ``jnp.sin`` itself (3e-8 to 6e-8 here)."""
    x = np.concatenate([np.linspace(-100, 100, 200_001), np.linspace(-1e-3, 1e-3, 1001),
                        np.pi / 2 * np.arange(-60, 61)]).astype(np.float32)
    s, c = jax.jit(fastmath.sincos)(x)
    x64 = x.astype(np.float64)
    assert s.dtype == jnp.float32
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(x64))) < 1.2e-7
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(x64))) < 1.2e-7
    # odd/even symmetry (on a grid symmetric about 0) and the exact value at 0
    xs = np.linspace(-100, 100, 20_001).astype(np.float32)
    assert np.array_equal(xs[::-1], -xs)
    ss, cs = jax.jit(fastmath.sincos)(xs)
    np.testing.assert_array_equal(np.asarray(ss)[::-1], -np.asarray(ss))
    np.testing.assert_array_equal(np.asarray(cs)[::-1], np.asarray(cs))
    assert float(jax.jit(fastmath.sincos)(np.float32(0))[1]) == 1.0


def test_sincos_float64_is_jnp():
    """float64 keeps ``jnp.sin``/``jnp.cos`` (the reference match to 1e-12 depends on it)."""
    x = jnp.linspace(-10, 10, 101, dtype=jnp.float64) if jax.config.jax_enable_x64 else None
    if x is None:
        pytest.skip("needs x64")
    s, c = fastmath.sincos(x)
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))


def test_sincos_gradient():
    """d/dx (sin, cos) = (cos, -sin) to float32 rounding."""
    x = jnp.linspace(-4, 4, 33, dtype=jnp.float32)
    ds = jax.vmap(jax.grad(lambda v: fastmath.sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: fastmath.sincos(v)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(np.asarray(x, np.float64)), atol=3e-7)
    np.testing.assert_allclose(dc, -np.sin(np.asarray(x, np.float64)), atol=3e-7)


def test_materialize_is_the_identity():
    """Values (negative, NaN, inf, integers, booleans) and tangents pass through unchanged,
    batched or not."""
    v = (jnp.array([-3.0, jnp.nan, -jnp.inf, 0.0, 2.5]), jnp.array([-7, 0, 3, -1, 9], jnp.int32),
         jnp.array([True, False, True, False, False]))
    out = jax.jit(lambda v: _fusion.materialize(v))(v)
    for a, b in zip(out, v):
        np.testing.assert_array_equal(a, b)
    out = jax.vmap(lambda a, i, p: _fusion.materialize((a, i, p)))(*v)
    for a, b in zip(out, v):
        np.testing.assert_array_equal(a, b)
    f = lambda x: jnp.sum(_fusion.materialize((x * x, x))[0])  # noqa: E731
    x = jnp.array([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(jax.grad(f)(x), 2 * x)
    np.testing.assert_array_equal(jax.jvp(f, (x,), (jnp.ones(3),))[1], 2 * jnp.sum(x))


def test_materialize_mixed_batching_and_derivatives():
    """Under ``vmap`` a value that is the same for every run stays unbatched beside batched
    ones (one kernel per shape); the tangent and the transpose are the identity too, also under
    ``vmap`` of ``grad`` and ``grad`` of ``vmap``, and with one input not differentiated."""
    c = jnp.float32(1.5)
    xs = jnp.array([1.0, -2.0, 3.0], jnp.float32)
    out = jax.jit(jax.vmap(lambda x: _fusion.materialize((x, c, 2 * c, x > 0))))(xs)
    np.testing.assert_array_equal(out[0], xs)
    np.testing.assert_array_equal(out[1], np.full(3, 1.5))
    np.testing.assert_array_equal(out[2], np.full(3, 3.0))
    jaxpr = jax.make_jaxpr(jax.vmap(lambda x: _fusion.materialize((x, c, x > 0))))(xs)
    eqn = next(e for e in jaxpr.eqns if e.primitive is _fusion.materialize_p)
    assert [v.aval.shape for v in eqn.outvars] == [(3,), (), (3,)]
    np.testing.assert_array_equal(out[3], xs > 0)

    def f(x, k):
        a, b = _fusion.materialize((jnp.sin(x) * k, k * k))
        return a + b

    per_run = jax.vmap(jax.grad(f, argnums=(0, 1)), (0, None))(xs, c)
    np.testing.assert_allclose(per_run[0], np.cos(xs) * 1.5, rtol=1e-6)
    np.testing.assert_allclose(per_run[1], np.sin(xs) + 3.0, rtol=1e-6)
    g = jax.jit(jax.grad(lambda k: jnp.sum(jax.vmap(f, (0, None))(xs, k))))(c)
    np.testing.assert_allclose(g, np.sum(np.sin(xs)) + 3 * 3.0, rtol=1e-6)
    jf = jax.jit(jax.jacfwd(lambda k: jax.vmap(f, (0, None))(xs, k)))(c)
    np.testing.assert_allclose(jf, np.sin(xs) + 3.0, rtol=1e-6)


def test_materialize_step_derivatives():
    """``materialize_step`` is the identity on values, tangents and cotangents, under ``jit``,
    ``vmap`` (also with a time per run), ``grad``, ``jacfwd`` and second order; its tangents
    go through the conditional, its cotangents through one ``materialize_p`` kernel."""
    xs = jnp.array([1.0, -2.0, 3.0], jnp.float32)
    t = jnp.float32(0.25)

    def f(x, t):
        a, i = _fusion.materialize_step((jnp.sin(x) * x, jnp.int32(3)), t)
        return a * i

    want = 3 * (np.cos(xs) * xs + np.sin(xs))
    np.testing.assert_allclose(jax.jit(jax.vmap(jax.grad(f), (0, None)))(xs, t), want,
                               rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(jax.grad(f))(xs, t + xs * 0), want, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(jax.jacfwd(lambda x: jax.vmap(f, (0, None))(x, t)))(xs),
                               np.diag(want), rtol=1e-6)
    h = jax.vmap(jax.grad(jax.grad(f)), (0, None))(xs, t)  # d2/dx2 of 3 x sin x
    np.testing.assert_allclose(h, 3 * (2 * np.cos(xs) - xs * np.sin(xs)), rtol=1e-5)
    # forward mode: a conditional; reverse mode: none (one materialize_p on the cotangents)
    conds = lambda g, *a: sum(jax.jit(g).lower(*a).as_text().count(op)  # noqa: E731
                              for op in ("stablehlo.case", "stablehlo.if"))
    assert conds(lambda x: jax.jvp(lambda y: f(y, t), (x,), (x,)), xs[0]) == 1
    assert conds(jax.grad(lambda y: f(y, t)), xs[0]) == 0
    grad_jaxpr = str(jax.make_jaxpr(jax.grad(lambda y: f(y, t)))(xs[0]))
    assert grad_jaxpr.count("jaxvs_materialize") == 2  # the value and its cotangent


def test_remat_stores_the_kept_values_only(capsys):
    """``remat`` stores its arguments and the values marked ``keep`` (here a mask), nothing
    else; the gradient is the plain one."""
    from jax.ad_checkpoint import print_saved_residuals

    from jaxvs._speed import keep, remat

    def step(x):
        m = keep(jnp.sin(x) > 0)
        return jnp.sum(jnp.where(m, jnp.sin(x) * x, x))

    x = jnp.array([1.0, -1.0, 4.0], jnp.float32)
    print_saved_residuals(remat(step), x)
    saved = capsys.readouterr().out.strip().splitlines()
    assert len(saved) == 2 and "from the argument" in saved[0]
    assert saved[1].startswith("bool[3] named 'jaxvs_keep'")
    np.testing.assert_array_equal(jax.grad(remat(step))(x), jax.grad(step)(x))


@pytest.fixture(scope="module")
def batch():
    sc = jaxvs.paper_scenario(duration=0.1, dtype="float32")
    pay = jnp.linspace(0.0, 1.0, 21)
    return sc, pay


@contextlib.contextmanager
def _no_fusion_points():
    """Every fusion point of the loop replaced by the identity while inside (test
    instrumentation: the modules' names patched, the caches of the jitted functions that
    trace them cleared on entry and exit). The arm models' law stages (reference rates,
    torque) hold fusion points too."""
    mods = (closed_loop, digital, rollout, two_link, planar_model)
    saved = [(m, n, getattr(m, n)) for m in mods for n in ("materialize", "materialize_step")
             if hasattr(m, n)]
    traced = (rollout._simulate, rollout._rhs_stage, digital._controller_rhs, digital._held_rhs,
              digital._plant_ddq)

    def clear():  # the jitted functions that read the patched names while tracing
        for f in traced:
            f.clear_cache()
        rollout._batchable.cache_clear()

    for m, n, _ in saved:
        setattr(m, n, (lambda v: v) if n == "materialize" else (lambda v, t: v))
    clear()
    try:
        yield
    finally:
        for m, n, f in saved:
            setattr(m, n, f)
        clear()


def _runs(sc, pay, tile):
    f = jax.jit(jax.vmap(lambda p: jaxvs.simulate(sc.replace(
        plant=sc.plant.replace(payload=p)), save_every=25, tile=tile)))
    return f(pay)


@pytest.mark.slow
def test_tiles_change_no_bit(batch):
    """A batch of 21 runs in tiles of 8 (three tiles, the last padded) gives the same bits as
    one vmapped batch, trajectories, final states and metrics."""
    sc, pay = batch
    a, b = _runs(sc, pay, 8), _runs(sc, pay, 1000)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_tiles_gradients(batch):
    """Reverse mode through a batch in tiles agrees with forward mode (1e-4) and with a
    central difference of the tiled forward pass (to 2e-3 of the largest component: the
    float32 objective's rounding divided by 2h, h = 0.01 in a log gain);
    the tangent rule is the plain batched loop."""
    sc, pay = batch

    def obj(logk):
        one = lambda p: jaxvs.simulate(sc.replace(  # noqa: E731
            controller=sc.controller.replace(K=jnp.diag(jnp.exp(logk))),
            plant=sc.plant.replace(payload=p)), save_every=0,
            checkpoint_every=25, tile=8).metrics.ise
        return jnp.mean(jax.vmap(one)(pay))

    x = jnp.log(jnp.array([200.0, 150.0]))
    g8 = jax.jit(jax.grad(obj))(x)  # (jitted: one program each, compiled once)
    jf8 = jax.jit(jax.jacfwd(obj))(x)
    np.testing.assert_allclose(jf8, g8, rtol=1e-4)
    h = 1e-2
    f = jax.jit(obj)  # (one compiled program for the four values)
    fd = [(f(x.at[i].add(h)) - f(x.at[i].add(-h))) / (2 * h) for i in range(2)]
    np.testing.assert_allclose(g8, fd, rtol=2e-3, atol=2e-3 * float(np.max(np.abs(fd))))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["digital loop", "feature pattern"])
def test_fusion_points_change_no_result(case):
    """The fusion points are identities: the digital loop's (the controller's stage
    derivative, a frame's noise, the plant's state after the substeps) and those of a feature
    pattern's right-hand side. Against the same loop with every fusion point replaced by the
    identity (patched in for this test, the caches cleared), float64 runs over 0.5 s agree
    to 1e-12 relative: rounding only (quantisation off, so that no pixel flips;
    docs/model.md §11). The pattern has two points: the loop without its fusion points
    compiled in 14.5 s with two, 26.5 s with the square's four (the points' count changes
    only the size of the right-hand side that the points are fused around)."""
    if case == "digital loop":
        sc = jaxvs.realistic_scenario(dtype="float64", duration=0.5)
        sc, key = sc.replace(sensor=sc.sensor.replace(quantize=0.0)), jax.random.key(2)
    else:
        sc = jaxvs.paper_scenario(dtype="float64", duration=0.5)
        pattern = centred_pattern(sc, np.array([[0.02, 0.01], [-0.02, -0.01]]))
        sc, key = sc.replace(pattern=pattern), None

    def run():
        r = jaxvs.simulate(sc, save_every=0, key=key)
        return np.concatenate([np.asarray(r.final.flat()),
                               [float(r.metrics.ise), float(r.metrics.effort)]])

    def fusion_points():
        text = str(jax.make_jaxpr(lambda s: jaxvs.simulate(s, save_every=0, key=key))(sc))
        return text.count("jaxvs_materialize")

    new, n_new = run(), fusion_points()
    with _no_fusion_points():
        old, n_old = run(), fusion_points()
    assert n_new > 0 and n_old == 0, (n_new, n_old)
    assert np.all(np.isfinite(new))
    np.testing.assert_allclose(new, old, rtol=1e-12, atol=1e-12)
