import numpy as np
import pytest


from companion.base.config import load
from companion.core.model import Model


@pytest.fixture(scope="session")
def vehicle():
    return load("vehicle")


@pytest.fixture(scope="session")
def model(vehicle):
    return Model.from_config(vehicle)


@pytest.fixture(scope="session")
def ctrl_default():
    return load("controller", "default")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
