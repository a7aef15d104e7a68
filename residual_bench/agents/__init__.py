"""Agent building blocks with Acme's interfaces (Acme is not a dependency)."""

from residual_bench.agents.loop import EnvironmentLoop
from residual_bench.agents.replay import ReplayBuffer, Transition
from residual_bench.agents.specs import Actor, EnvironmentSpec, Learner, VariableSource, make_environment_spec
