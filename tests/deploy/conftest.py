import pytest

from dwamlib.policy import Policy


@pytest.fixture(scope="module")
def policy():
    return Policy.untrained(seed=0)
