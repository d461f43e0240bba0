"""A control law checked before anything compiles (docs/guides/custom_controller.md): its
initial state, torque, state rate (and the held and discrete forms the scenario uses) are
traced once on one run's shapes (``jax.eval_shape``: nothing is computed), so a law that does
not fit the interface raises a :class:`~jaxvs.errors.ControllerError` naming what is wrong.
The result is cached per law class and scenario structure."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import fields as _fields

_CHECKED: set = set()


def _one_run(sc):
    """``sc`` as abstract one-run values of its dtype (batch axes dropped)."""
    nb = _fields.batch_ndim(sc)
    dtype = jnp.dtype(sc.dtype)

    def leaf(a):
        shape = tuple(np.shape(a)[nb:])
        return jax.ShapeDtypeStruct(shape, dtype)

    return jax.tree_util.tree_map(leaf, sc)


def check_controller(sc) -> None:
    """Trace the scenario's law once on one run (its ``init``, ``torque``, ``derivative``;
    with a digital controller also the update form's pieces). Raises
    :class:`~jaxvs.errors.ControllerError`."""
    one = _one_run(sc)
    key = (jax.tree_util.tree_structure(one),
           tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves(one)))
    if key in _CHECKED:
        return
    from .closed_loop import control, derive, filter_accels, initial_state, reading, \
        sense_obstacle

    def probe(sc):
        P = derive(sc)
        x0 = initial_state(P, sc)
        arm = P.arm
        tr = arm.trig(x0.q)
        p = arm.tip(tr)
        s_o = P.path.position_terms(jnp.zeros((), jnp.dtype(sc.dtype)))
        xi = (arm.project(P.kc, tr, p, s_o) if not P.n_points else
              tuple(arm.project(P.kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1]))
                    for d in P.points))
        _, f_img = sense_obstacle(P, tr, p)
        ddz, ddxo = filter_accels(P, x0, x0.z, f_img)
        rd = reading(P, jnp.zeros((), jnp.dtype(sc.dtype)), x0.q, x0.dq, tr, xi, x0, ddxo,
                     ddz, f_img)
        out = control(P, rd, x0.controller)
        if sc.control_period and str(sc.control_update) == "rk4_held":
            drive = control(P, rd, x0.controller, held=True)[1]
            out = out + (P.law.held_rate_terms(drive, x0.controller, P.arm),)
        if P.law.discrete:
            out = out + (P.law.update_terms(rd, x0.controller, sc.control_period),)
        return out

    jax.eval_shape(probe, one)
    _CHECKED.add(key)
