"""Shared machinery of the locomotion plants: physics, task hooks, environment.

Each plant is a dm_control ``control.Environment`` whose ``Task`` reproduces a
Gymnasium v5 MuJoCo env (same MJCF file from the installed ``gymnasium``
package, frame skip, observation, reward, healthy rule, reset noise, 1000-step
limit) and applies a hidden actuator mode in ``before_step``.

Stepping matches Gymnasium exactly: ``mj_step(model, data, frame_skip)`` then
``mj_rnePostConstraint`` (dm_control's legacy step and its invalid-state check
are bypassed; an unstable simulation shows up as an unhealthy, terminated
state, as it does in Gymnasium).

Each plant exposes its named layout (``Plant.layout``, a :class:`PlantLayout`):
actuator names and which observation entries hold the qpos / qvel of each
actuated joint, derived from the MJCF model and the task's observation builder
(``observation_parts``).

The control cost is charged on the command ``u`` the agent sends (Gymnasium
charges the action it is given); the hidden mode changes what the motor does,
not the bill, so the reward carries no direct trace of the mode.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
from collections.abc import Mapping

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


def clip(x, low, high):
    """``np.clip(x, low, high)``, value for value (NaN stays NaN), without its
    Python-level dispatch: two ufunc calls. The plants call it every step."""
    return np.minimum(np.maximum(x, low), high)


def sum_of_squares(x):
    """``float(np.sum(np.square(x)))``, bit for bit (the same pairwise reduction)."""
    return float(np.add.reduce(np.multiply(x, x), axis=None))


# ----------------------------------------------------------------------------
# Named layout: which observation entries are which joint's position / velocity
# ----------------------------------------------------------------------------

class NameIndex(Mapping):
    """A frozen, ordered, hashable ``name -> int`` map (e.g. actuator -> obs index)."""

    __slots__ = ("_items", "_map")

    def __init__(self, items):
        self._items = tuple((str(k), int(v)) for k, v in items)
        self._map = dict(self._items)
        if len(self._map) != len(self._items):
            names = [k for k, _ in self._items]
            raise ValueError(f"duplicate names in {names}")

    def __getitem__(self, name):
        try:
            return self._map[name]
        except KeyError:
            raise KeyError(f"{name!r} is not one of {list(self._map)}") from None

    def __iter__(self):
        return iter(self._map)

    def __len__(self):
        return len(self._items)

    def __hash__(self):
        return hash(self._items)

    def __eq__(self, other):
        return isinstance(other, NameIndex) and self._items == other._items

    def __repr__(self):
        return f"NameIndex({dict(self._items)})"


@dataclasses.dataclass(frozen=True)
class ObsSegment:
    """A contiguous block of the observation vector copied from one physics array.

    ``observation[start:stop]`` holds ``source.ravel()[source_start:source_start + stop - start]``
    (possibly clipped), ``source`` naming the ``physics.data`` array (``qpos``, ``qvel``,
    ``cfrc_ext``).
    """

    source: str
    start: int
    stop: int
    source_start: int

    def obs_index(self, source, k):
        """Observation index of entry ``k`` of ``source``, or None if this segment lacks it."""
        if source == self.source and self.source_start <= k < self.source_start + self.stop - self.start:
            return self.start + k - self.source_start
        return None


@dataclasses.dataclass(frozen=True)
class PlantLayout:
    """The named layout of a plant, derived from its MJCF model and observation builder.

    * ``actuator_names`` -- one per actuator, in action order: the MJCF actuator's
      name, or the name of the joint it drives when it has none (Gymnasium's files
      name none, so these are joint names: ``thigh_joint``, ``hip_1``, ...);
    * ``actuator_joints`` -- the joint each actuator drives;
    * ``obs_qpos_index[actuator]`` / ``obs_qvel_index[actuator]`` -- the observation
      entry holding that joint's position / velocity;
    * ``segments`` -- where each physics array sits in the observation;
      ``obs_state_index`` lists the entries that come from ``qpos`` or ``qvel``;
    * ``gait_actuator`` -- the actuator whose joint drives the gait (the plant's
      ``GAIT_JOINT``), the coordinate of the ``phase`` feature.
    """

    env: str
    obs_dim: int
    joint_names: tuple
    actuator_names: tuple
    actuator_joints: tuple
    obs_qpos_index: NameIndex
    obs_qvel_index: NameIndex
    segments: tuple
    gait_actuator: str

    @property
    def num_actuators(self):
        return len(self.actuator_names)

    @property
    def obs_state_index(self):
        """Observation indexes of the qpos and qvel parts, in observation order."""
        return tuple(i for s in self.segments if s.source in ("qpos", "qvel") for i in range(s.start, s.stop))


def plant_layout(task, physics):
    """Build a :class:`PlantLayout` from the model and ``task.observation_parts``."""
    model = physics.model
    segments, start = [], 0
    for source, source_start, values in task.observation_parts(physics):
        n = int(np.size(values))
        segments.append(ObsSegment(source, start, start + n, int(source_start)))
        start += n

    def obs_index(source, k, joint):
        for seg in segments:
            i = seg.obs_index(source, k)
            if i is not None:
                return i
        raise ValueError(f"{task.NAME}: the {source} entry {k} of joint {joint!r} is not in the observation")

    joint_names = tuple(model.id2name(j, "joint") for j in range(model.njnt))
    names, joints, qpos, qvel = [], [], [], []
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError(f"{task.NAME}: actuator {a} does not drive a joint; only joint actuators are supported")
        j = int(model.actuator_trnid[a, 0])
        joint = joint_names[j]
        if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(f"{task.NAME}: actuator {a} drives joint {joint!r}, which is not a hinge or slide joint")
        names.append(model.id2name(a, "actuator") or joint)
        joints.append(joint)
        qpos.append(obs_index("qpos", int(model.jnt_qposadr[j]), joint))
        qvel.append(obs_index("qvel", int(model.jnt_dofadr[j]), joint))
    if task.GAIT_JOINT not in joints:
        raise ValueError(f"{task.NAME}: GAIT_JOINT = {task.GAIT_JOINT!r} is not an actuated joint; "
                         f"actuated joints: {joints}")
    return PlantLayout(
        env=task.NAME, obs_dim=start, joint_names=joint_names, actuator_names=tuple(names),
        actuator_joints=tuple(joints), obs_qpos_index=NameIndex(zip(names, qpos)),
        obs_qvel_index=NameIndex(zip(names, qvel)), segments=tuple(segments),
        gait_actuator=names[joints.index(task.GAIT_JOINT)])


class LocomotionPhysics(engine.Physics):
    """Physics stepped exactly like Gymnasium's ``MujocoEnv``."""

    def step(self, nstep=1):
        mujoco.mj_step(self.model.ptr, self.data.ptr, nstep)
        mujoco.mj_rnePostConstraint(self.model.ptr, self.data.ptr)


class LocomotionTask(control.Task):
    """Base task: reset noise, actuator hook, Gymnasium-equivalent reward.

    Subclasses set ``XML``, ``FRAME_SKIP``, ``RESET_NOISE``, ``GAIT_JOINT`` and
    implement ``observation_parts``, ``is_healthy``, ``forward_position`` and
    ``extra_cost``.
    """

    XML = ""
    FRAME_SKIP = 1
    RESET_NOISE = 5e-3
    CTRL_COST = 1e-3
    HEALTHY_REWARD = 1.0
    NAME = ""
    GAIT_JOINT = ""  # the actuated joint whose angle/velocity trace the gait cycle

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
            self._dt = physics.model.opt.timestep * self.FRAME_SKIP  # a model constant: read once
        qpos, qvel = self.reset_state(self._init_rng)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
        if len(self._actuators) > 1:
            self._active = int(self._pert_rng.choice(len(self._actuators), p=self._weights))
        self._actuators[self._active].new_episode(self._pert_rng)
        self._schedules[self._active].new_episode(self._pert_rng)
        self._t = 0
        self._lam = 0.0

    # -- the generators between episodes (training snapshots) ----------------------
    def rng_state(self):
        """The states of the reset-noise and perturbation generators: with them, the
        episodes after an episode boundary are drawn exactly as they would have been."""
        return {"init": self._init_rng.bit_generator.state, "pert": self._pert_rng.bit_generator.state}

    def set_rng_state(self, state):
        """Install :meth:`rng_state`'s output (taken on a task of the same spec)."""
        if not isinstance(state, dict) or set(state) != {"init", "pert"}:
            raise ValueError(f"{self.NAME}: rng state must be a dict with keys 'init' and 'pert', got {state!r}")
        self._init_rng.bit_generator.state = state["init"]
        self._pert_rng.bit_generator.state = state["pert"]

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
        # one reduction decides for finite commands; the elementwise check only when it is not
        if not math.isfinite(float(np.add.reduce(u))) and not np.isfinite(u).all():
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
        forward = (x_after - self._x_before) / self._dt
        u = self._last_u
        healthy = self.HEALTHY_REWARD if self._healthy else 0.0
        return forward + healthy - self.CTRL_COST * sum_of_squares(u) - self.extra_cost(physics)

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
    def observation_parts(self, physics):
        """The observation builder: ``[(source, source_start, values), ...]``.

        ``values`` are entries ``source_start, source_start + 1, ...`` of the
        flattened ``physics.data.<source>`` (possibly clipped); the observation is
        their concatenation. :func:`plant_layout` reads the same list to name the
        entries.
        """
        raise NotImplementedError

    def observation_vector(self, physics):
        return np.concatenate([values for _, _, values in self.observation_parts(physics)])

    def is_healthy(self, physics):
        raise NotImplementedError

    def forward_position(self, physics):
        return float(physics.data.qpos[0])

    def extra_cost(self, physics):
        return 0.0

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
        self._layout = plant_layout(task, physics)

    def rng_state(self):
        """The task's generators (:meth:`LocomotionTask.rng_state`); the physics is reset each episode."""
        return self._task.rng_state()

    def set_rng_state(self, state):
        self._task.set_rng_state(state)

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

    @property
    def layout(self):
        """The :class:`PlantLayout`: actuator names and their observation entries."""
        return self._layout

    @property
    def episode_length(self):
        """The time limit in steps (the task's ``episode_length``)."""
        return self._step_limit

    def privileged_info(self):
        """Mode, current severity, per-episode parameters, schedule (and t_s).

        For tests, analysis and oracle baselines only: agents never see it.
        """
        return self._task.privileged_info()

    def actuated_qvel_index(self):
        """Index into the observation vector of each actuator's joint velocity."""
        return np.asarray(tuple(self._layout.obs_qvel_index.values()))


def make_physics(task_cls):
    return LocomotionPhysics.from_xml_path(gymnasium_asset(task_cls.XML))
