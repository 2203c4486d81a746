"""MJX SO-101 pick-and-place: scene, JAX renderer, env, scripted expert, collection, batched evaluation."""

from jaxact.sim import so101
from jaxact.sim.collect import collect
from jaxact.sim.env import CONDITIONS, EnvConfig, EnvState, PickPlaceEnv
from jaxact.sim.evaluate import HOLD_PARAMS, EvalResult, RandomPolicy, evaluate, wilson_interval
from jaxact.sim.expert import ScriptedExpert

__all__ = ["so101", "collect", "CONDITIONS", "EnvConfig", "EnvState", "PickPlaceEnv", "EvalResult", "HOLD_PARAMS",
           "RandomPolicy", "evaluate", "wilson_interval", "ScriptedExpert"]
