"""runs.prepare: simulate's host set-up (params, policy, keys, scenes) timed by stage, before any compile."""

import numpy as np

from jaxdrive.scenarios import runs
from jaxdrive.scenarios.batch import seed_batch


def test_prepare_times_each_stage_and_builds_the_batch_simulate_runs():
    spec = runs.run_spec(scenario="highway-idm", scenes=3, seconds=2, seed=5, mode="kinematic")
    p = runs.prepare(spec)
    assert list(p.split) == ["params", "policy", "keys", "scenes"]
    assert all(v >= 0 for v in p.split.values()) and sum(p.split.values()) <= p.wall_seconds + 1e-9
    assert p.cpu_seconds >= 0 and p.secs == 2 and list(p.seeds) == [5, 6, 7]
    keys = p.args[0]
    scenes, values = seed_batch(p.dist, keys, np.arange(3) + 5, p.sc)  # the same draw, built again
    for a, b in zip(scenes, p.scenes):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # a scene is its seed: seed 6 alone is the second scene of the batch from seed 5 (parameters and placement)
    alone = runs.prepare(runs.run_spec(scenario="highway-idm", scenes=1, seconds=2, seed=6, mode="kinematic"))
    for a, b in zip(alone.scenes, p.scenes):
        assert np.array_equal(np.asarray(a)[0], np.asarray(b)[1])
    for a, b in zip(alone.values, p.values):
        assert np.array_equal(np.asarray(a)[0], np.asarray(b)[1])
    assert np.asarray(p.scenes.valid).shape == (3, spec.n_vehicles)
