import numpy as np
import pytest

from covariant.models import random_model


@pytest.fixture(params=[0, 1, 2], ids=lambda s: f"seed{s}")
def random_mdp(request):
    rng = np.random.default_rng(100 + request.param)
    return random_model(4, 3, rng, name=f"mdp{request.param}")


@pytest.fixture(params=[0, 1], ids=lambda s: f"seed{s}")
def random_pomdp(request):
    rng = np.random.default_rng(200 + request.param)
    return random_model(4, 2, rng, n_observations=3, name=f"pomdp{request.param}")


FIRST = ("test_readme.py",)
"""Test files that run first: ``make test`` spreads whole files over two pytest-xdist workers (``--dist loadfile``) in
collection order, and the README's commands (one module fixture, about four minutes) finish soonest on a worker of
their own from the start."""


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in FIRST)  # stable: every other test keeps its order
