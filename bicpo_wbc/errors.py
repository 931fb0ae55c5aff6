"""The base of the bicpo_wbc package's exceptions: every error its modules raise (the rollout,
costs, episodes, data, training, evaluation, the simulation lab) is a `BicpoError`, so a caller
can catch the package's errors in one clause. The packages below it have their own bases:
`robots.errors.RobotError`, `controllers.errors.ControllerError`, `policies.errors.PolicyError`."""


class BicpoError(Exception):
    """Base class of the bicpo_wbc package's errors."""
