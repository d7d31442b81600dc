import pytest

from bera.sim.scene import new_client


@pytest.fixture(scope="module")
def client():
    c = new_client()
    yield c
    c.disconnect()
