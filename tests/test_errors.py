"""Every package's errors hang under its own base, so a caller can catch one package's errors in
one clause: robots -> RobotError, controllers -> ControllerError, policies -> PolicyError,
bicpo_wbc -> BicpoError."""

import importlib
import inspect
import pkgutil

import pytest

from bicpo_wbc.errors import BicpoError
from controllers.errors import ControllerError
from policies.errors import PolicyError
from robots.errors import RobotError

BASES = {"robots": RobotError, "controllers": ControllerError, "policies": PolicyError, "bicpo_wbc": BicpoError}


def _modules(package: str):
    root = importlib.import_module(package)
    yield root
    for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
        yield importlib.import_module(info.name)


def _errors(package: str) -> list[type]:
    found = []
    for module in _modules(package):
        for _, value in inspect.getmembers(module, inspect.isclass):
            if value.__module__ == module.__name__ and issubclass(value, Exception) and not issubclass(value, Warning):
                found.append(value)
    return found


@pytest.mark.parametrize("package", sorted(BASES))
def test_every_error_of_a_package_is_its_base(package):
    errors = _errors(package)
    assert errors, f"no exception classes found in {package}"
    outside = [f"{e.__module__}.{e.__qualname__}" for e in errors if not issubclass(e, BASES[package])]
    assert not outside, outside


def test_the_bases_are_distinct_and_the_specific_errors_keep_their_builtin_kinds():
    from bicpo_wbc.runtime.rollout import RolloutError
    from controllers.safety import InvalidChunkError
    from policies.bicpo_vla.config import BicpoConfigError

    assert len({BicpoError, ControllerError, PolicyError, RobotError}) == 4
    assert not issubclass(BicpoError, (ControllerError, PolicyError, RobotError))
    for error in (RolloutError, InvalidChunkError, BicpoConfigError):
        assert issubclass(error, ValueError)  # callers that catch ValueError still do
