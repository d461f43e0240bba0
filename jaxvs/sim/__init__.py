"""Simulation: a scenario, its closed loop and the rollout (docs/model.md §8, §11).

``scenario`` (:class:`~jaxvs.Scenario` and its presets) and ``validation`` (every bad value
refused before compiling); ``closed_loop`` (the per-run constants ``Params`` and the
continuous loop's right-hand side, read top to bottom: camera → filters → force → controller
→ adaptation → plant); ``digital`` (a digital controller's tick); ``integrators`` (RK4,
Euler); ``rollout`` (:func:`~jaxvs.simulate`: ``lax.scan`` over the step with streaming
metrics); ``status`` (failure codes); ``batch`` (batched scenarios for studies and tuning).
"""
