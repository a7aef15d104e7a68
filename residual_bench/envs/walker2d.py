"""Walker2d: Gymnasium ``Walker2d-v5`` (default arguments) on dm_control."""

from residual_bench.envs.base import LocomotionTask, clip


class Walker2dTask(LocomotionTask):
    NAME = "walker2d"
    XML = "walker2d_v5.xml"
    FRAME_SKIP = 4
    RESET_NOISE = 5e-3
    GAIT_JOINT = "thigh_joint"  # the right thigh

    def observation_parts(self, physics):
        d = physics.data
        return [("qpos", 1, d.qpos[1:]), ("qvel", 0, clip(d.qvel, -10.0, 10.0))]

    def is_healthy(self, physics):
        z, angle = physics.data.qpos[1], physics.data.qpos[2]
        return bool(0.8 < z < 2.0 and -1.0 < angle < 1.0)
