"""Hopper: Gymnasium ``Hopper-v5`` (default arguments) on dm_control."""

import numpy as np

from residual_bench.envs.base import LocomotionTask, clip


class HopperTask(LocomotionTask):
    NAME = "hopper"
    XML = "hopper.xml"
    FRAME_SKIP = 4
    RESET_NOISE = 5e-3
    GAIT_JOINT = "thigh_joint"

    def observation_parts(self, physics):
        d = physics.data
        return [("qpos", 1, d.qpos[1:]), ("qvel", 0, clip(d.qvel, -10.0, 10.0))]

    def is_healthy(self, physics):
        d = physics.data
        z, angle = d.qpos[1], d.qpos[2]
        if not (z > 0.7 and -0.2 < angle < 0.2):
            return False
        # every |state| < 100, NaN failing (Gymnasium: all(-100 < s < 100) on qpos[2:], qvel)
        return bool(np.abs(d.qpos[2:]).max() < 100.0 and np.abs(d.qvel).max() < 100.0)
