"""Ant: Gymnasium ``Ant-v5`` (default arguments) on dm_control.

Observation (105 entries): qpos[2:] (13), qvel (14), and the clipped external
contact forces ``cfrc_ext[1:]`` (78); reward adds a contact cost; reset noise is
uniform for qpos and Gaussian for qvel, as in Gymnasium.
"""

import numpy as np

from residual_bench.envs.base import LocomotionTask, clip, sum_of_squares


class AntTask(LocomotionTask):
    NAME = "ant"
    XML = "ant.xml"
    FRAME_SKIP = 5
    RESET_NOISE = 0.1
    CTRL_COST = 0.5
    CONTACT_COST = 5e-4
    MAIN_BODY = 1
    GAIT_JOINT = "hip_1"

    def reset_state(self, rng):
        n = self.RESET_NOISE
        qpos = self.init_qpos + rng.uniform(-n, n, size=self.init_qpos.size)
        qvel = self.init_qvel + n * rng.standard_normal(self.init_qvel.size)
        return qpos, qvel

    def _contact_forces(self, physics):
        return clip(physics.data.cfrc_ext, -1.0, 1.0)

    def observation_parts(self, physics):
        d = physics.data
        forces = self._contact_forces(physics)
        return [("qpos", 2, d.qpos[2:]), ("qvel", 0, d.qvel), ("cfrc_ext", forces.shape[1], forces[1:].ravel())]

    def is_healthy(self, physics):
        d = physics.data
        state = np.concatenate((d.qpos, d.qvel))
        return bool(np.isfinite(state).all() and 0.2 <= d.qpos[2] <= 1.0)

    def forward_position(self, physics):
        return float(physics.data.xpos[self.MAIN_BODY, 0])

    def extra_cost(self, physics):
        return self.CONTACT_COST * sum_of_squares(self._contact_forces(physics))
