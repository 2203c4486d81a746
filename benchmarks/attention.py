"""Training attention (dropout 0.1 on the probabilities) at ACT's shapes: fused Pallas kernels against the unfused
XLA path, forward + backward, one JSON line per shape.

    python3 benchmarks/attention.py            # GPU: ACT default, batch 8, 2 x 480x640 (602 encoder tokens), bf16
    python3 benchmarks/attention.py --tiny     # CPU smoke check (Pallas interpreter, tiny shapes)
    python3 benchmarks/attention.py --shapes encoder_self --blocks 64x64 128x64 64x64x8x3   # launch sweep

Each line: ms per forward + backward for both paths (median of ``--repeats`` timed loops of ``--steps`` calls,
after a compile-and-warm-up call), the ratio, what the fused path's probe found and the largest gradient
difference between the two paths. With several ``--blocks`` (block_q x block_k, optionally x num_warps x
num_stages; the library's default is 64x64x4x2), the fused path is timed at each (``fused_ms_by_block``);
``fused_ms`` stays the first.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import numpy as np

# (name, queries, keys, masked): encoder self-attention over [latent, state, 2 x 15 x 20 image tokens]; decoder
# self- and cross-attention over the 100-step chunk; the VAE encoder over [cls, state, 100 actions], padded.
ACT_SHAPES = (("encoder_self", 602, 602, False), ("decoder_cross", 100, 602, False),
              ("decoder_self", 100, 100, False), ("vae_encoder_masked", 102, 102, True))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--layers", type=int, default=4, help="calls per timed step (ACT's encoder has 4 layers)")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--shapes", nargs="+", choices=[shape[0] for shape in ACT_SHAPES],
                        help="only these ACT shapes (default: all)")
    parser.add_argument("--blocks", nargs="+", default=["64x64"], metavar="QxK[xWxS]",
                        help="fused launches to time: block_q x block_k (powers of two >= 16), optionally "
                             "x num_warps x num_stages (default 64x64, i.e. 64x64x4x2)")
    args = parser.parse_args(argv)

    def valid(b):
        return (len(b) in (2, 4) and min(b) >= 1 and b[0] >= 16 and b[1] >= 16
                and not b[0] & (b[0] - 1) and not b[1] & (b[1] - 1))

    try:
        blocks = [tuple(int(n) for n in b.lower().split("x")) for b in args.blocks]
    except ValueError:
        blocks = []
    if not blocks or not all(valid(b) for b in blocks):
        parser.error(f"--blocks: expected QxK or QxKxWARPSxSTAGES, block sizes powers of two >= 16 "
                     f"(e.g. 128x64 or 64x64x8x3), got {args.blocks}")
    blocks = [b if len(b) == 4 else (*b, 4, 2) for b in blocks]

    import jax
    import jax.numpy as jnp

    from jaxact.models.kernels import attention
    from jaxact.models.kernels.config import pallas_attention_matches

    interpret = args.tiny or jax.default_backend() != "gpu"
    shapes = (("tiny", 24, 20, True),) if args.tiny else [s for s in ACT_SHAPES if not args.shapes or s[0] in args.shapes]
    if args.tiny:
        args.batch, args.heads, args.head_dim, args.steps, args.repeats = 2, 2, 16, 2, 1
        blocks = [(min(q, 32), min(k, 32), w, st) for q, k, w, st in blocks]  # tiny sequences: blocks <= 32
    dtype = jnp.dtype(args.dtype)
    rng = np.random.default_rng(0)
    for name, query_len, key_len, masked in shapes:
        q_shape, k_shape = (args.batch, query_len, args.heads, args.head_dim), (args.batch, key_len, args.heads,
                                                                                 args.head_dim)
        q = jnp.asarray(rng.normal(size=q_shape) / np.sqrt(args.head_dim), dtype)
        k, v = (jnp.asarray(rng.normal(size=k_shape), dtype) for _ in range(2))
        key_mask = jnp.asarray(np.arange(key_len)[None, :] < rng.integers(key_len // 2, key_len + 1,
                                                                           (args.batch, 1))) if masked else None
        cotangent = jnp.asarray(rng.normal(size=q_shape), dtype)
        matches, detail = pallas_attention_matches(dtype.name, q_shape, k_shape, masked, 0.1, interpret=interpret)
        line = {"benchmark": "attention", "shape": name, "q": list(q_shape), "k": list(k_shape), "masked": masked,
                "dtype": dtype.name, "layers_per_step": args.layers, "device": jax.devices()[0].device_kind,
                "jax": jax.__version__, "fused_probe": matches, "fused_probe_detail": detail}
        grads = {}
        paths = [("unfused", attention.attention)] + [
            ("fused" if i == 0 else f"fused_{bq}x{bk}x{w}x{st}",
             functools.partial(attention.flash_attention, block_q=bq, block_k=bk, num_warps=w, num_stages=st,
                               interpret=interpret))
            for i, (bq, bk, w, st) in enumerate(dict.fromkeys(blocks))]
        for path, fn in paths:
            def step(q, k, v, seed, fn=fn):
                def loss(q, k, v):
                    return jnp.sum(fn(q, k, v, key_mask, seed, 0.1).astype(jnp.float32) * cotangent)
                total = 0.0
                for layer in range(args.layers):  # independent calls, as ACT's layers are
                    g = jax.grad(loss, argnums=(0, 1, 2))(q, k, v)
                    total = total + sum(jnp.sum(x.astype(jnp.float32)) for x in g)
                    q = q + (1e-3 * g[0]).astype(q.dtype)
                return total, g
            jitted = jax.jit(step)
            seed = jnp.array([1, 2], jnp.uint32)
            try:
                start = time.perf_counter()
                _, grads[path] = jax.block_until_ready(jitted(q, k, v, seed))
                compile_s = time.perf_counter() - start
                times = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    for i in range(args.steps):
                        out = jitted(q, k, v, seed + jnp.uint32(i))
                    jax.block_until_ready(out)
                    times.append((time.perf_counter() - start) / args.steps * 1e3)
                line[f"{path}_ms"] = float(np.median(times))
                line[f"{path}_compile_s"] = compile_s
            except Exception as err:  # noqa: BLE001 - report and go on to the next path
                line[f"{path}_error"] = f"{type(err).__name__}: {err}"[:600]
        if len(paths) > 2:
            first = "x".join(str(n) for n in blocks[0])
            line["fused_ms_by_block"] = {first: line.get("fused_ms"), **{
                name[len("fused_"):]: line.get(f"{name}_ms") for name, _ in paths[2:]}}
        if "fused_ms" in line and "unfused_ms" in line:
            line["unfused_over_fused"] = line["unfused_ms"] / line["fused_ms"]
            line["max_grad_diff"] = max(float(jnp.max(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32))))
                                        for a, b in zip(grads["fused"], grads["unfused"]))
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
