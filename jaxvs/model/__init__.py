"""The model: one module per stage of the closed loop (docs/model.md §1–§14).

=================  ==============================================================  ========
module             concept                                                         model.md
=================  ==============================================================  ========
``kinematics``     forward kinematics of the paper's 2-link arm                    §1
``dynamics``       the paper's 2-link arm: ``Plant``, H, C, g, the regressor Y     §2
``robot``          the arm interface (``Arm``, ``ArmModel``), ``hcg``              §1–§3
``two_link``       the paper's arm's model (closed forms) behind the interface     §1–§3
``planar``         the general planar n-link arm, by stage: ``PlanarArm``          §14
``camera``         camera in hand: projection, image Jacobians                     §3
``target``         the object's path                                               §4
``filters``        the object-velocity filter                                      §4
``impedance``      obstacle, fictitious force, impedance filter                    §5
``controller``     the control law and its gains                                   §6
``adaptation``     the sigma-modification update law                               §7
``features``       several feature points and the least-squares law                §10
``sensor``         camera timing, noise, quantisation, field of view               §11
``actuator``       torque limits                                                   §11
``baselines``      the controllers compared with the paper's law                   §12
``workspace``      reach and start-clearance checks of a scenario's geometry       §4–§5
=================  ==============================================================  ========

Each stage has a scalar "component" form (``*_terms``: one array per component, as the
closed loop uses it) and a public vector form over arrays with any leading batch axes.
"""
