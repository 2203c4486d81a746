"""jaxact: learning SO-101 manipulation from a few demonstrations in JAX/Flax.

Subpackages: ``jaxact.data`` (LeRobotDataset I/O and the training loader), ``jaxact.models`` (ACT, BC,
training), ``jaxact.sim`` (MJX SO-101 pick-and-place and batched evaluation), ``jaxact.hw`` (the real arm).
"""

__version__ = "0.1.0"
