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
