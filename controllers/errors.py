"""Exceptions raised by the controllers package, and the conversion of inputs that raises them."""

import numpy as np


class ControllerError(Exception):
    """Base class of the controllers package's errors."""


class InvalidTargetError(ControllerError, ValueError):
    """A joint target of the wrong shape, non-finite, or outside the position limits.

    Such a target is never sent to the servo.
    """


class InvalidStateError(ControllerError, ValueError):
    """A servo state of the wrong shape, non-finite, or outside the limits."""


class TrajectoryError(ControllerError, RuntimeError):
    """Ruckig could not produce a trajectory within the limits for a target."""


def real_array(values, what: str, error: type[Exception]) -> np.ndarray:
    """`values` as a float64 array, or `error` naming `what` when it is not an array of real
    numbers (text, None, ragged sequences, complex numbers, booleans)."""
    try:
        array = np.asarray(values)
        if array.dtype.kind not in "iuf":
            raise TypeError(f"dtype {array.dtype}")
        return array.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        raise error(f"{what} is not an array of real numbers ({type(values).__name__}: {exc})") from None
