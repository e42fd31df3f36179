"""Shared fixtures. BLAS is limited to one thread before numpy loads: several
processes share two cores, and oversubscribed BLAS threads slow them tenfold."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
import pytest

from tloc_core.dynamics import Model
from tloc_core.params import Parameters, default_parameters


@pytest.fixture(scope="session")
def params() -> Parameters:
    return default_parameters()


@pytest.fixture(scope="session")
def robot(params):
    return params.robot


@pytest.fixture(scope="session")
def model(robot) -> Model:
    return Model.from_robot(robot)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20141)


def random_state(rng: np.random.Generator) -> np.ndarray:
    """A state well away from singular poses: angles within ±1.2 rad, speeds within ±3 rad/s."""
    q = rng.uniform(-1.2, 1.2, 3)
    theta = q + rng.uniform(-0.02, 0.02, 3)
    return np.concatenate([q, rng.uniform(-3, 3, 3), theta, rng.uniform(-3, 3, 3)])
