"""One error family: every bad input raises a subclass of :class:`~jaxvs.JaxvsError` whose message
names the field or option and its valid range (``docs/model.md`` gives the ranges)."""

from __future__ import annotations


class JaxvsError(ValueError):
    """Base class of every jaxvs input error (a ``ValueError``)."""


class ScenarioError(JaxvsError):
    """An invalid scenario; the message names the field and the valid range."""


class ControllerError(ScenarioError):
    """A control law that does not fit the interface (docs/guides/custom_controller.md): a
    torque of the wrong shape or dtype, a state rate that does not match the state, a gain
    that is not an array, a read of something the observation does not have."""


class UncertaintyError(JaxvsError):
    """A badly stated uncertainty model (unknown field, negative spread, bad bounds)."""


class StudyError(JaxvsError):
    """Bad study input (chunk size, ranges, names, output folder) or a resume that does not
    match."""


class TuningError(JaxvsError):
    """A badly stated tuning problem; the message names the field and what is allowed."""


class StatusError(JaxvsError):
    """A value that is not one run's status code (a :class:`jaxvs.Status` bit mask)."""


class TheoryError(JaxvsError):
    """A scenario outside the Section 5 argument (not the adaptive controller, ``Gamma`` not
    symmetric positive definite, image noise), or bad arguments to the theory checks."""


class StudyWarning(UserWarning):
    """Something a study did on its own and says: a chunk file set aside and recomputed, a
    stale lock of its output folder taken over."""
