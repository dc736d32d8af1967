"""Fixtures of the simulator tests: simulator processes; their test-side nodes' DDS settings.

The simulators run with LOCALHOST discovery and the default transports (support.sim.SIM_ENV);
``ros_env`` gives test/conftest.py's ``ros_factory`` the same.
"""

import pytest


@pytest.fixture
def sims():
    """Start simulators with sims.start(...); all are stopped at teardown, also on failure."""
    from support.sim import start_sim
    started = []

    class Factory:
        def start(self, *args, **kwargs):
            sim = start_sim(*args, **kwargs)
            started.append(sim)
            return sim

    yield Factory()
    for sim in started:
        try:
            sim.stop()
        except Exception:   # already killed; nothing must be left behind
            pass


@pytest.fixture
def ros_env():
    """Return the simulators' DDS environment for the test-side nodes."""
    from support.sim import SIM_ENV
    return SIM_ENV
