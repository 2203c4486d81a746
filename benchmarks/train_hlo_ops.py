"""How many kernel-like XLA ops one ACT train step runs, by where they come from: a launch-count estimate (no
GPU needed, not a timing).

    python benchmarks/train_hlo_ops.py                       # default ACT, bf16, batch 2 of 96x128 images
    python benchmarks/train_hlo_ops.py --variants new optax_norm flat_adam

Compiles ``jaxact.models.train.make_train_step`` (LeRobot's preset: clip 10 + AdamW, backbone lr group) on this
backend and walks the optimised HLO's entry computation. Each instruction that launches work (not tuple
plumbing, parameters, constants or bitcasts) is put in one bucket by its ``op_name`` metadata (for a fusion: its
fused computation's root): ``forward/<module>`` (inside the loss's jvp), ``backward`` (its transpose),
``param_casts`` (fp32 -> bf16 of the master params), ``update`` (optimizer, clip and norm metrics: outside the
loss), ``unattributed``. Image size changes the tensors, not the op count. Variants: ``new`` (the library),
``optax_norm`` (optax's one-reduction-per-leaf norms), ``flat_adam`` (each Adam wrapped in ``optax.flatten``).
XLA:GPU fuses differently from XLA:CPU (horizontal fusion of small independent ops, for one): the counts are
an estimate of per-leaf work, not GPU kernels. One JSON line per variant.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from act_profile import flat_adamw  # noqa: E402  (benchmarks/ is on sys.path when run)
from sim_hlo_ops import OPCODE, PLUMBING, computations  # noqa: E402
from train_step import benchmark_config, benchmark_train_step, benchmark_variables, make_batch  # noqa: E402

_MODULES = ("backbone", "vae_encoder", "encoder", "decoder")


def bucket(op_name: str) -> str:
    if "transpose(" in op_name:
        return "backward"
    if "jvp(" in op_name:
        if "convert_element_type" in op_name and "ACT" not in op_name:
            return "param_casts"
        module = next((m for m in _MODULES if f"/{m}" in op_name), "other")
        return f"forward/{module}"
    return "update" if op_name else "unattributed"


def count_ops(hlo_text: str) -> dict:
    bodies, entry = computations(hlo_text)
    buckets, opcodes = collections.Counter(), collections.Counter()
    for line in bodies[entry]:
        match = OPCODE.search(line)
        if not match or match.group(1) in PLUMBING:
            continue
        opcodes[match.group(1)] += 1
        name = re.search(r'op_name="([^"]*)"', line)
        called = re.search(r"calls=(%[\w.\-]+)", line)
        if name is None and called and called.group(1) in bodies:  # a fusion: its root's metadata
            root = next((l for l in bodies[called.group(1)] if "ROOT" in l), "")
            name = re.search(r'op_name="([^"]*)"', root)
        buckets[bucket(name.group(1) if name else "")] += 1
    return {"kernel_like": sum(opcodes.values()), "by_origin": dict(buckets.most_common()),
            "by_opcode": dict(opcodes.most_common(8))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["new"], choices=("new", "optax_norm", "flat_adam"))
    parser.add_argument("--image-size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    parser.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    parser.add_argument("--tiny", action="store_true", help="the tiny ACT of train_step.py --tiny")
    args = parser.parse_args(argv)

    import jax
    import optax

    from jaxact.models import act, train
    from jaxact.models.train import TrainConfig, create_train_state

    global_norm = train.step.global_norm
    for variant in args.variants:
        # optax_norm: the step's grad-norm metric (which the clip takes) from optax, one reduction per leaf.
        train.step.global_norm = optax.global_norm if variant == "optax_norm" else global_norm
        config, norm_stats = benchmark_config(tuple(args.image_size), args.tiny, args.dtype)
        config = act.resolve_kernels(config)
        variables = benchmark_variables(config, norm_stats)
        flat = flat_adamw(train, TrainConfig.act_study(compute_dtype=args.dtype)) if variant == "flat_adam" else None
        step, optimizer = benchmark_train_step(config, norm_stats, args.dtype, 2, 1, optimizer=flat)
        state = step.place_state(create_train_state(variables, optimizer, seed=0))
        batch = step.place_batch(make_batch(np.random.default_rng(0), config, 2, tuple(args.image_size)))
        hlo = step.jitted.lower(state, batch).compile().as_text()
        print(json.dumps({"benchmark": "train_hlo_ops", "variant": variant, "dtype": args.dtype,
                          "parameter_leaves": len(jax.tree.leaves(variables["params"])), **count_ops(hlo),
                          "backend": jax.default_backend(), "jax": jax.__version__}), flush=True)
    train.step.global_norm = global_norm
    return 0


if __name__ == "__main__":
    sys.exit(main())
