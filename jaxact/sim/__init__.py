"""MJX SO-101 pick-and-place: scene, JAX renderer, env, scripted expert, collection, batched evaluation."""
