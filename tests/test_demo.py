"""The demo's embedded starting point is a working HalfCheetah identity policy."""

import numpy as np

from lowdim.commands.demo import DEMO, embedded_policy_path
from lowdim.evaluate import mean_return
from lowdim.policy import load_policy


def test_embedded_policy_is_a_working_halfcheetah_policy():
    policy = load_policy(embedded_policy_path(), env="HalfCheetah")
    assert policy.W.shape == (6, 17)
    assert np.all(policy.std > 0)
    # Plain ARS reaches ~5600 on this seed; a broken file or a wrong normaliser stays near 0.
    assert mean_return(policy, DEMO["env"], episodes=2, steps=1000, seed=0) > 4000
