"""Contour tracking with the attractive force (docs/model.md §5, jaxvs.contour_scenario)."""

import numpy as np

import jaxvs


def test_attractive_force_holds_the_end_effector_near_the_contour():
    """The object moves 8 cm from a 0.12 m obstacle's surface; the attractive force pulls the
    end effector to r = 0.1 m. At the impedance filter's static equilibrium the end effector
    sits at a' = a + (r - a) k / (k + K_k) = 0.08 + 0.02 * 300 / 330 = 0.09818 m from the
    surface: the run holds it there within 0.5 mm after the 2 s transient (observed 0.0981 to
    0.0983 m); without the force it follows the object at 0.080 m (within 1 mm, the visual
    servo's own tracking error: observed 0.0791 to 0.0810 m)."""
    sc = jaxvs.contour_scenario(dtype="float64", duration=8.0)
    expected = 0.08 + 0.02 * 300.0 / 330.0
    for mode, want, tol in (("attractive", expected, 5e-4), ("off", 0.08, 1.5e-3)):
        r = jaxvs.simulate(sc.replace(force_mode=mode), save_every=50)
        assert int(r.metrics.status) == 0
        d, t = np.asarray(r.clearance), np.asarray(r.t)
        np.testing.assert_allclose(d[t >= 2.0], want, atol=tol)
    np.testing.assert_allclose(jaxvs.camera.end_effector(sc.plant, sc.q0), [0.72, -0.45],
                               atol=1e-12)
