"""Fixtures of the unicycle_sim tests: simulator processes and a test-side ROS node.

``ros_factory`` here overrides test/conftest.py's: the simulator tests drive the simulator
with support.sim.Ros (EventsExecutor, LOCALHOST discovery, the default transports).
"""

import pytest


@pytest.fixture
def sims():
    """Start simulators with sims.start(...); all are stopped at teardown, also on failure."""
    from support.sim import Sim
    started = []

    class Factory:
        def start(self, *args, **kwargs):
            sim = Sim(*args, **kwargs)
            started.append(sim)
            return sim

    yield Factory()
    for sim in started:
        try:
            sim.stop()
        except Exception:   # already killed; nothing must be left behind
            pass


@pytest.fixture
def ros_factory(monkeypatch):
    from support.sim import Ros
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    made = []

    def make(domain):
        ros = Ros(domain)
        made.append(ros)
        return ros
    yield make
    for ros in made:
        ros.close()
