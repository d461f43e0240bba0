"""The general planar n-link arm (docs/model.md §14; the paper's eq. 2–4 for any n).

Conventions of docs/model.md §1: joint ``i`` turns link ``i`` relative to link ``i - 1``,
``q1`` is measured from the downward vertical, the absolute angles are
``phi_i = q1 + ... + q_i`` and the tip (the camera, on link n, camera angle ``phi = phi_n``) is

    p(q) = sum_i l_i [sin phi_i, -cos phi_i].

Parameters ([chosen], docs/model.md §14): three per link,
``theta_i = (m_i lc_i² + I_i, m_i lc_i, m_i)``, ``3n`` entries in link order, the tip payload
folded into link n. With ``w_k = [cos phi_k, sin phi_k]`` (``dp / dphi_k = l_k w_k``), the
mass outboard of link ``a``, ``mbar_a = sum_{j>a} theta_j3``, the first moment about joint ``a``
of everything from link ``a`` outward, ``mu_a = theta_a2 + l_a mbar_a``, and
``D_a = theta_a1 + l_a² mbar_a``, the Lagrangian of docs/model.md §14 is, in the absolute
rates ``Omega = phi' = S q'`` (``S`` the lower-triangular matrix of ones),

    T = ½ Omega^T M Omega,  M_aa = D_a,  M_ab = K_ab cos(phi_a - phi_b),  K_ab = l_a mu_b (a < b)
    U = -g sum_a mu_a cos phi_a.

Its Christoffel matrix in the absolute angles is ``C_phi,kj = K_kj sin(phi_k - phi_j) Omega_j``
(zero diagonal; ``M' - 2 C_phi = -K_kj sin(phi_k - phi_j) (Omega_k + Omega_j)`` is skew), and
the linear change of coordinates ``phi = S q`` carries everything to the joints:

    H = S^T M S,  C(q, q') = S^T C_phi(Omega) S,  g = S^T (g mu_a sin phi_a)_a

(``S^T z`` is the reverse cumulative sum of ``z``). All of it is linear in ``theta`` with the
known lengths ``l`` and gravity ``g``, so the same functions evaluate the true plant (``theta``)
and the controller's model (``theta^``); ``m_1`` (``theta_13``) never enters. For n = 2 these
are docs/model.md §2's formulas exactly.

The ``*_terms`` functions work on scalar components, the form of the closed loop: a vector is a
tuple of n arrays (``q[i]`` is joint ``i + 1``), ``theta`` a tuple of 3n arrays, a matrix a
nested tuple ``A[row][col]``, ``tr`` the :class:`ArmTrig` of the absolute angles. The public
functions take arrays with trailing axes ``(..., n)`` and any leading batch axes.

The package, by stage (each module has the component forms of its stage):

- :mod:`~jaxvs.model.planar.params`: the true plant :class:`PlanarArm`, its validation and
  ``theta`` (and the maps to and from the paper's 7-vector);
- :mod:`~jaxvs.model.planar.kinematics`: :class:`ArmTrig`, the running sums, the tip, the
  camera angle and the tip Jacobian;
- :mod:`~jaxvs.model.planar.dynamics`: ``H``, ``C``, ``g``, the energies, the forward
  dynamics, the regressor and friction;
- :mod:`~jaxvs.model.planar.camera`: projection, reconstruction and the image Jacobians;
- :mod:`~jaxvs.model.planar.api`: the public vector functions;
- :mod:`~jaxvs.model.planar.model`: the arm's :class:`~jaxvs.model.robot.ArmModel`,
  ``PlanarModel`` (what the closed loop calls; :meth:`PlanarArm.model`).

This package's namespace holds the public names of the first five (the extremes of ``H`` that
Section 5 needs are :mod:`jaxvs.analysis.inertia`'s).
"""

from __future__ import annotations

from .params import PlanarArm as PlanarArm
from .params import planar_arm as planar_arm
from .params import arm_n as arm_n
from .params import validate_arm as validate_arm
from .params import THREE_LINK as THREE_LINK
from .params import effective_last_link as effective_last_link
from .params import theta_components as theta_components
from .params import theta_from_arm as theta_from_arm
from .params import theta_after_step as theta_after_step
from .params import arm_from_plant as arm_from_plant
from .params import theta_to_paper as theta_to_paper
from .params import theta_from_paper as theta_from_paper
from .params import is_arm as is_arm
from .kinematics import ArmTrig as ArmTrig
from .kinematics import arm_trig as arm_trig
from .kinematics import cumulative as cumulative
from .kinematics import reverse_cumulative as reverse_cumulative
from .kinematics import differences as differences
from .kinematics import relative as relative
from .kinematics import end_effector_terms as end_effector_terms
from .kinematics import camera_angle_terms as camera_angle_terms
from .kinematics import tip_jacobian_terms as tip_jacobian_terms
from .dynamics import Moments as Moments
from .dynamics import moments as moments
from .dynamics import absolute_inertia_terms as absolute_inertia_terms
from .dynamics import inertia_terms as inertia_terms
from .dynamics import inertia_apply_terms as inertia_apply_terms
from .dynamics import coriolis_terms as coriolis_terms
from .dynamics import coriolis_apply_terms as coriolis_apply_terms
from .dynamics import gravity_terms as gravity_terms
from .dynamics import potential_energy_terms as potential_energy_terms
from .dynamics import kinetic_energy_terms as kinetic_energy_terms
from .dynamics import dynamics_terms as dynamics_terms
from .dynamics import solve_spd_terms as solve_spd_terms
from .dynamics import forward_dynamics_terms as forward_dynamics_terms
from .dynamics import regressor_terms as regressor_terms
from .dynamics import regressor_apply as regressor_apply
from .dynamics import regressor_transpose_apply as regressor_transpose_apply
from .dynamics import friction_terms as friction_terms
from .dynamics import FRICTION_SCALE as FRICTION_SCALE
from .camera import project_terms as project_terms
from .camera import reconstruct_terms as reconstruct_terms
from .camera import image_jacobian_terms as image_jacobian_terms
from .camera import image_jacobian_rate_terms as image_jacobian_rate_terms
from .api import inertia as inertia
from .api import coriolis as coriolis
from .api import gravity as gravity
from .api import inverse_dynamics as inverse_dynamics
from .api import regressor as regressor
from .api import forward_dynamics as forward_dynamics
from .api import friction as friction
from .api import kinetic_energy as kinetic_energy
from .api import potential_energy as potential_energy
from .api import end_effector as end_effector
from .api import tip_jacobian as tip_jacobian
from .api import project as project
from .api import image_jacobian as image_jacobian
from .api import object_jacobian as object_jacobian
from .api import object_jacobian_rate as object_jacobian_rate
from .api import image_jacobian_rate as image_jacobian_rate
from .api import hcg as hcg

__all__ = [
    "PlanarArm", "planar_arm", "arm_n", "validate_arm", "THREE_LINK", "effective_last_link",
    "theta_components", "theta_from_arm", "theta_after_step", "arm_from_plant", "theta_to_paper",
    "theta_from_paper", "ArmTrig", "arm_trig", "cumulative", "reverse_cumulative", "differences",
    "relative", "end_effector_terms", "camera_angle_terms", "tip_jacobian_terms", "Moments",
    "moments", "absolute_inertia_terms", "inertia_terms", "inertia_apply_terms", "coriolis_terms",
    "coriolis_apply_terms", "gravity_terms", "potential_energy_terms", "kinetic_energy_terms",
    "dynamics_terms", "solve_spd_terms", "forward_dynamics_terms", "regressor_terms",
    "regressor_apply", "regressor_transpose_apply", "friction_terms", "project_terms",
    "reconstruct_terms", "image_jacobian_terms", "image_jacobian_rate_terms", "inertia",
    "coriolis", "gravity", "inverse_dynamics", "regressor", "forward_dynamics", "friction",
    "kinetic_energy", "potential_energy", "end_effector", "tip_jacobian", "project",
    "image_jacobian", "object_jacobian", "object_jacobian_rate", "image_jacobian_rate", "hcg",
    "is_arm", "FRICTION_SCALE",
]
