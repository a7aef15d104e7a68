"""Shared machinery of the locomotion plants: physics, task hooks, environment.

Each plant is a dm_control ``control.Environment`` whose ``Task`` reproduces a
Gymnasium v5 MuJoCo env (same MJCF file from the installed ``gymnasium``
package, frame skip, observation, reward, healthy rule, reset noise, 1000-step
limit) and applies a hidden actuator mode in ``before_step``.

Stepping matches Gymnasium exactly: ``mj_step(model, data, frame_skip)`` then
``mj_rnePostConstraint`` (dm_control's legacy step and its invalid-state check
are bypassed; an unstable simulation shows up as an unhealthy, terminated
state, as it does in Gymnasium).

The control cost is charged on the command ``u`` the agent sends (Gymnasium
charges the action it is given); the hidden mode changes what the motor does,
not the bill, so the reward carries no direct trace of the mode.
"""

from __future__ import annotations

import collections
import os

import dm_env
import mujoco
import numpy as np
from dm_control.mujoco import engine
from dm_control.rl import control
from dm_env import specs



def gymnasium_asset(name):
    """Path of an MJCF file shipped inside the installed ``gymnasium`` package."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("residual_bench needs the 'gymnasium' package for its MJCF assets")
    path = os.path.join(spec.submodule_search_locations[0], "envs", "mujoco", "assets", name)
    if not os.path.exists(path):
        raise FileNotFoundError(f"gymnasium does not ship {name!r} (looked for {path})")
    return path


class LocomotionPhysics(engine.Physics):
    """Physics stepped exactly like Gymnasium's ``MujocoEnv``."""

    def step(self, nstep=1):
        mujoco.mj_step(self.model.ptr, self.data.ptr, nstep)
        mujoco.mj_rnePostConstraint(self.model.ptr, self.data.ptr)


class LocomotionTask(control.Task):
    """Base task: reset noise, actuator hook, Gymnasium-equivalent reward.

    Subclasses set ``XML``, ``FRAME_SKIP``, ``RESET_NOISE`` and implement
    ``observation_vector``, ``is_healthy``, ``forward_position`` and
    ``extra_cost``.
    """

    XML = ""
    FRAME_SKIP = 1
    RESET_NOISE = 5e-3
    CTRL_COST = 1e-3
    HEALTHY_REWARD = 1.0
    NAME = ""

    def __init__(self, actuators, schedules, weights, episode_length, seed):
        # actuators: list of Actuator (one per mixture component; one for a plain task)
        self._actuators = actuators
        self._schedules = schedules
        self._weights = np.asarray(weights, dtype=float)
        self.episode_length = int(episode_length)
        root = np.random.SeedSequence(seed)
        init_ss, pert_ss = root.spawn(2)
        # Reset noise and perturbation draws use separate streams, so the first
        # observation of an episode is the same across modes for one seed.
        self._init_rng = np.random.default_rng(init_ss)
        self._pert_rng = np.random.default_rng(pert_ss)
        self._active = 0
        self._t = 0
        self._last_u = None
        self._x_before = None
        self.init_qpos = None
        self.init_qvel = None

    # -- dm_control Task hooks ------------------------------------------------
    def initialize_episode(self, physics):
        if self.init_qpos is None:
            self.init_qpos = physics.data.qpos.copy()
            self.init_qvel = physics.data.qvel.copy()
            self._ctrl_low = physics.model.actuator_ctrlrange[:, 0].copy()
            self._ctrl_high = physics.model.actuator_ctrlrange[:, 1].copy()
        qpos, qvel = self.reset_state(self._init_rng)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
        if len(self._actuators) > 1:
            self._active = int(self._pert_rng.choice(len(self._actuators), p=self._weights))
        self._actuators[self._active].new_episode(self._pert_rng)
        self._schedules[self._active].new_episode(self._pert_rng)
        self._t = 0
        self._lam = 0.0

    def reset_state(self, rng):
        """Gymnasium's ``reset_model`` noise (uniform for qpos and qvel)."""
        n = self.RESET_NOISE
        qpos = self.init_qpos + rng.uniform(-n, n, size=self.init_qpos.size)
        qvel = self.init_qvel + rng.uniform(-n, n, size=self.init_qvel.size)
        return qpos, qvel

    def before_step(self, action, physics):
        u = np.asarray(action, dtype=np.float64)
        m = self._ctrl_low.size
        if u.shape != (m,):
            raise ValueError(f"{self.NAME}: action has shape {u.shape}, expected ({m},)")
        if not np.isfinite(u).all():
            raise ValueError(f"{self.NAME}: action has non-finite entries: {u.tolist()}")
        self._last_u = u
        self._lam = self._schedules[self._active](self._t)
        a = self._actuators[self._active].apply(u, self._lam, self._ctrl_low, self._ctrl_high)
        physics.set_control(a)
        self._x_before = self.forward_position(physics)

    def after_step(self, physics):
        self._t += 1
        self._healthy = self.is_healthy(physics)  # once per step, for reward and termination

    def get_observation(self, physics):
        return collections.OrderedDict(observation=self.observation_vector(physics))

    def get_reward(self, physics):
        x_after = self.forward_position(physics)
        dt = physics.model.opt.timestep * self.FRAME_SKIP
        forward = (x_after - self._x_before) / dt
        u = self._last_u
        healthy = self.HEALTHY_REWARD if self._healthy else 0.0
        return forward + healthy - self.CTRL_COST * float(np.sum(np.square(u))) - self.extra_cost(physics)

    def get_termination(self, physics):
        if not self._healthy:
            return 0.0
        return None

    def observation_spec(self, physics):
        n = self.observation_vector(physics).size
        return collections.OrderedDict(
            observation=specs.Array((n,), np.float64, name="observation"))

    def action_spec(self, physics):
        low = physics.model.actuator_ctrlrange[:, 0].astype(np.float64)
        high = physics.model.actuator_ctrlrange[:, 1].astype(np.float64)
        return specs.BoundedArray((low.size,), np.float64, low, high, name="command")

    # -- per-env pieces --------------------------------------------------------
    def observation_vector(self, physics):
        raise NotImplementedError

    def is_healthy(self, physics):
        raise NotImplementedError

    def forward_position(self, physics):
        return float(physics.data.qpos[0])

    def extra_cost(self, physics):
        return 0.0

    SKIP_QPOS = 1  # leading qpos entries left out of the observation

    def actuated_qvel_index(self, physics):
        """Observation index of the velocity of the joint each actuator drives."""
        model = physics.model
        joints = model.actuator_trnid[:, 0]
        dofs = model.jnt_dofadr[joints]
        return (model.nq - self.SKIP_QPOS) + dofs

    # -- hidden state, for tests and oracles -----------------------------------
    def privileged_info(self):
        if self.init_qpos is None:
            raise RuntimeError(f"{self.NAME}: privileged_info() before the first reset(); call reset() first")
        act = self._actuators[self._active]
        sched = self._schedules[self._active]
        info = {
            "mode": act.mode,
            "severity": float(self._lam),
            "step": self._t,
            "params": act.episode_params(),
            "prev_applied": act.prev_applied.copy(),
        }
        info.update(sched.info())
        return info


class Plant(control.Environment):
    """A locomotion plant: dm_control ``Environment`` with a hidden actuator.

    Termination (unhealthy) takes priority over the time limit: a step that is
    both ends with ``discount=0``; the time limit alone ends with ``discount=1``.
    """

    def __init__(self, physics, task, task_id=None):
        super().__init__(physics, task, n_sub_steps=task.FRAME_SKIP, legacy_step=False)
        self._step_limit = task.episode_length
        self.task_id = task_id
        self._obs_spec = task.observation_spec(physics)
        self._act_spec = task.action_spec(physics)

    def step(self, action):
        if self._reset_next_step:
            return self.reset()
        task, physics = self._task, self._physics
        task.before_step(action, physics)
        physics.step(self._n_sub_steps)
        task.after_step(physics)
        reward = task.get_reward(physics)
        observation = task.get_observation(physics)
        self._step_count += 1
        discount = task.get_termination(physics)
        if discount is None and self._step_count >= self._step_limit:
            discount = 1.0
        if discount is not None:
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, observation)

    def observation_spec(self):
        return self._obs_spec

    def action_spec(self):
        return self._act_spec

    @property
    def num_actuators(self):
        return int(self._act_spec.shape[0])

    def privileged_info(self):
        """Mode, current severity, per-episode parameters, schedule (and t_s).

        For tests, analysis and oracle baselines only: agents never see it.
        """
        return self._task.privileged_info()

    def actuated_qvel_index(self):
        """Index into the observation vector of each actuator's joint velocity."""
        return self._task.actuated_qvel_index(self._physics)


def make_physics(task_cls):
    return LocomotionPhysics.from_xml_path(gymnasium_asset(task_cls.XML))
