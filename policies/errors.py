"""The base of the policies package's exceptions: every error a policy module raises is a
`PolicyError`, so a caller can catch the package's errors in one clause."""


class PolicyError(Exception):
    """Base class of the policies package's errors."""
