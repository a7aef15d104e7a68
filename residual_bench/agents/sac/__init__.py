"""SAC in JAX with Acme's shapes: config, networks, learning, acting."""

from residual_bench.agents.sac.acting import SACActor, SACAgent
from residual_bench.agents.sac.config import SACConfig
from residual_bench.agents.sac.learning import SACLearner, TrainingState
from residual_bench.agents.sac.networks import DoubleCritic, FlatEncoder, Policy, SACNetworks
