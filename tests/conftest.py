"""Shared fixtures: robots are built once per test session (building one takes ~0.1 s).

MuJoCo picks its OpenGL backend when it is first imported: offscreen EGL here, set before any
test module imports it, so that tests rendering in this process find a context (no display).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402
from hypothesis import settings  # noqa: E402

import robots  # noqa: E402

# Hypothesis: every run tries the same examples (derandomized: drawn from each test's own hash,
# no example database replaying earlier failures), so that a run passes or fails by the code
# alone, never by the draw. Cases found once stay as explicit @example. `--hypothesis-profile
# explore` draws new examples on every run (and `--hypothesis-seed N` picks them) to hunt for
# failures. No deadline in either: the machines are shared and loaded.
settings.register_profile("deterministic", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile("deterministic")


@pytest.fixture(scope="session", params=["panda", "aloha"])
def robot(request):
    """Each shipped robot in turn."""
    return robots.load_robot(request.param)


@pytest.fixture(scope="session")
def panda():
    return robots.load_robot("panda")


@pytest.fixture(scope="session")
def aloha():
    return robots.load_robot("aloha")


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny models on one torch thread: intra-op threads only add overhead at
    this size, and much more on a shared, loaded machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
