"""A run spec whose residual learns within a few hundred steps, for tests that train."""

from residual_bench.protocol import core, curves

# Small nets and early updates: a few hundred steps exercise every part of training.
TINY_SAC = {"min_replay_size": 200, "batch_size": 16, "hidden_sizes": [16, 16]}


def tiny_spec(spec, sac=None, **fields):
    """``spec`` with its ``fields`` replaced (e.g. ``train_steps``, ``eval_tasks``) and the
    SAC settings :data:`TINY_SAC` (``sac`` merged over them); its identity recomputed, and a
    curve spec's (one with checkpoints) run key."""
    spec = dict(spec, **fields)
    spec["hyperparameters"] = dict(spec["hyperparameters"], sac={**TINY_SAC, **(sac or {})})
    spec["identity"] = core.run_identity(spec)
    if "checkpoints" in spec:
        spec["run_key"] = curves.run_key(spec)
    return spec
