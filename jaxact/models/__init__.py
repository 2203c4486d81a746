"""Pure-functional Flax ACT and BC, the policy interface, training and checkpoints."""
