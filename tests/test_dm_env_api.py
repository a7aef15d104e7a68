"""dm_env's own conformance tests against every plant and residual env."""

import numpy as np
import pytest
from absl.testing import absltest
from dm_env import test_utils

import residual_bench as rb

CASES = [(env, task) for env in ("hopper", "walker2d", "ant") for task in ("clean", "stress", "switch-delay", "train-mixed")]


def _zero_expert(m):
    return lambda o: np.zeros(m)


@pytest.mark.parametrize("env,task", CASES)
@pytest.mark.parametrize("residual", [False, True])
def test_environment_mixin(env, task, residual):
    def make():
        if residual:
            m = rb.load(f"{env}/clean").num_actuators
            return rb.load_residual(f"{env}/{task}", seed=0, expert=_zero_expert(m))
        return rb.load(f"{env}/{task}", seed=0)

    class T(test_utils.EnvironmentTestMixin, absltest.TestCase):
        def make_object_under_test(self):
            return make()

        def make_action_sequence(self):
            rng = np.random.default_rng(0)
            spec = self.environment.action_spec()
            low = np.broadcast_to(spec.minimum, spec.shape)
            high = np.broadcast_to(spec.maximum, spec.shape)
            for _ in range(60):
                yield rng.uniform(low, high).astype(spec.dtype)

    names = [n for n in dir(T) if n.startswith("test_")]
    assert names
    for name in names:
        t = T(name)
        t.setUp()
        try:
            getattr(t, name)()
        finally:
            t.tearDown()
