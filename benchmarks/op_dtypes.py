"""Which dtypes the ACT train step's matmuls and convolutions run in, with their FLOPs (trace only, any machine).

Traces the jitted train step of `train_step.py` (default ACT config, batch 8, two 480x640 cameras) to a jaxpr
without compiling or allocating it, walks every sub-jaxpr (scan, custom_vjp, remat, ...), and prints one JSON line:

    {"benchmark": "act_op_dtypes", "compute_dtype": "bfloat16", "ops": [{"op": "conv_general_dilated",
     "dtypes": "bfloat16,bfloat16->bfloat16", "count": 59, "gflop": 1114.8}, ...], "total_gflop": ...}

A float32 matmul or conv in a bf16 step shows up as its own row. FLOPs are 2 x output size x contraction size
(for convs, the kernel's spatial size x input channels), an estimate, exact for forward ops.

    python benchmarks/op_dtypes.py                         # the default config
    python benchmarks/op_dtypes.py --tiny --image-size 64 96
"""

from __future__ import annotations

import argparse
import collections
import json

import jax
import numpy as np

from jaxact.models import act
from jaxact.models.train import create_train_state
from train_step import benchmark_config, benchmark_train_step, benchmark_variables, make_batch


def _sub_jaxprs(params):
    for value in params.values():
        for item in value if isinstance(value, (list, tuple)) else [value]:
            inner = getattr(item, "jaxpr", None)
            if inner is not None:
                yield getattr(inner, "jaxpr", inner) if not hasattr(inner, "eqns") else inner
            elif hasattr(item, "eqns"):
                yield item


def count_ops(jaxpr, counts, gflops) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in ("dot_general", "conv_general_dilated"):
            lhs, rhs = (v.aval for v in eqn.invars[:2])
            out = eqn.outvars[0].aval
            if name == "dot_general":
                (lhs_contract, _), _ = eqn.params["dimension_numbers"]
                contraction = np.prod([lhs.shape[i] for i in lhs_contract])
            else:
                spec = eqn.params["dimension_numbers"].rhs_spec  # (out, in, spatial...)
                contraction = np.prod([rhs.shape[i] for i in spec[1:]])
            key = (name, f"{lhs.dtype},{rhs.dtype}->{out.dtype}")
            counts[key] += 1
            gflops[key] += 2.0 * float(np.prod(out.shape)) * float(contraction) / 1e9
        for sub in _sub_jaxprs(eqn.params):
            count_ops(sub, counts, gflops)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--image-size", type=int, nargs=2, default=[480, 640])
    parser.add_argument("--tiny", action="store_true")
    args = parser.parse_args(argv)
    image_size = tuple(args.image_size)
    config, norm_stats = benchmark_config(image_size, args.tiny, args.dtype)
    config = act.resolve_kernels(config)
    step, optimizer = benchmark_train_step(config, norm_stats, args.dtype, args.batch, num_devices=1)
    state = jax.eval_shape(lambda: create_train_state(benchmark_variables(config, norm_stats), optimizer, seed=0))
    batch = make_batch(np.random.default_rng(0), config, args.batch, image_size)
    counts, gflops = collections.Counter(), collections.Counter()
    count_ops(jax.make_jaxpr(step.jitted)(state, batch).jaxpr, counts, gflops)
    ops = [{"op": op, "dtypes": dtypes, "count": counts[(op, dtypes)], "gflop": round(gflops[(op, dtypes)], 1)}
           for op, dtypes in sorted(counts, key=lambda key: -gflops[key])]
    print(json.dumps({"benchmark": "act_op_dtypes", "compute_dtype": args.dtype, "batch": args.batch,
                      "image_size": list(image_size), "tiny": args.tiny, "ops": ops,
                      "total_gflop": round(sum(gflops.values()), 1)}))


if __name__ == "__main__":
    main()
