"""Where the ACT train step's time goes on the GPU: variants of the step and its parts, one JSON line each.

    python3 benchmarks/act_profile.py                       # all parts, default ACT, batch 8, 2 x 480x640, bf16
    python3 benchmarks/act_profile.py --parts new baseline  # some of them
    python3 benchmarks/act_profile.py --tiny                # CPU smoke check (tiny model, 48x64, 2 steps)

Each part runs in a fresh child process (its own compile, its own peak-memory counter), one after the other, and
prints one JSON line (ms per step after warm-up, ``block_until_ready`` on the final state, compile seconds):

* ``new``: the library as it is (``make_train_step`` + LeRobot's optimizer preset, bf16 compute, fp32 master
  weights), plus a device trace of a few steps summarised as time per step by kernel class and the top kernels
  (``jax.profiler`` + ``ProfileData``; no TensorBoard needed).
* ``unfused_attention``: ``new`` with the training attention unfused (``KernelConfig(dropout_attention="xla")``:
  :func:`jaxact.models.kernels.attention.attention`, XLA kernels) instead of the fused Pallas kernels: what those
  buy.
* ``baseline``: the same step from the code under ``--baseline-root`` (a copy of another version's
  ``jaxact/``, e.g. ``git archive <commit> jaxact | tar -x -C .baseline``); skipped when that folder is absent.
* ``optax_norm``: ``new`` with ``optax.global_norm`` (one reduction per leaf) for the clip's grad norm
  instead of ``train.global_norm`` (groups of 32 concatenated leaves): what the grouped norm buys (the step's
  module attribute ``train.step.global_norm`` swapped in this part's process).
* ``separate_stem_pool``: ``new`` with the stem's ReLU then max-pool as two ops (``KernelConfig(stem_pool=
  "separate")``) instead of the fused ReLU + max-pool that keeps only an int8 index: what the fused one buys.
* ``param_norm_metric``: ``new`` plus the params' norm computed in every step instead of on demand at logging:
  what moving it out of the step buys.
* ``flat_adam``: ``new`` with each Adam of the optimizer wrapped in ``optax.flatten`` (moments as one flat
  vector per learning-rate group, so the update is a few large kernels instead of one per leaf): what that would
  buy; it changes the checkpointed optimizer-state layout, so it is not the default.
* ``flat_params``: the same loss and optimizer preset over the params held as one flat fp32 vector per
  learning-rate group (backbone / default), sliced into the model's tree inside the loss, through the library's
  ``make_train_step``: one cast, one clip norm and one Adam update per group instead of per-leaf kernels. The
  library's train state and checkpoints stay per leaf: what a flat parameter layout would buy.
* ``flax_dropout``: ``new`` with ``KernelConfig(dropout="flax")`` (flax's ``nn.Dropout`` for the feed-forward and
  residual dropouts) instead of the hashed keep mask recomputed in the backward pass: what the hashed one buys.
* ``no_attn_dropout``: ``new`` without dropout on the attention probabilities (so cuDNN flash attention runs in
  training too): what that would buy; it changes LeRobot's training recipe, so it is not the default.
* ``xla_attention``: ``new`` with the attention-probability dropout as a stored RngBitGenerator mask on
  ``attention.reference_attention``, differentiated by JAX (stored probabilities and masks), instead of
  :func:`jaxact.models.kernels.attention.attention`'s hashed mask and recomputing backward pass: what that buys.
* ``direct_stem``: ``new`` with the 7x7 stem conv run directly on the 3-channel input
  (``KernelConfig(stem_conv="direct")``) instead of over the space-to-depth input: what that buys.

The kernel variants are fields of the model config (``ACTConfig.kernels``), the rest resolved for one device as
the pipeline resolves them; each line says which kernels ran (``kernels``).
* ``parts``: backbone only (ResNet-18 forward + backward over the 2B camera images, bf16) and the optimizer
  only (clip + AdamW update over the fp32 params).

The batch lives on the device before timing (host-to-device copies are not in the timed steps).
``--dump-dir D`` also writes the optimised HLO of the step and the full kernel table there;
``python benchmarks/attribute_kernels.py D`` then splits the trace's time by model scope and pass.

A wall-clock budget (``--budget-s``) stops starting new parts; ``--child-timeout-s`` bounds each one (a full
step compiles in ~60 s on an H100).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAMERA_KEYS = ("observation.images.top", "observation.images.wrist")
TINY = dict(dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=2, n_vae_encoder_layers=2,
            chunk_size=10, n_action_steps=10)
PARTS = ("new", "unfused_attention", "baseline", "optax_norm", "flat_adam", "flat_params", "flax_dropout",
         "separate_stem_pool", "param_norm_metric", "no_attn_dropout", "xla_attention", "direct_stem", "parts")
# The parts that differ from ``new`` in the model's kernels only (ACTConfig.kernels fields).
KERNEL_PARTS = {"unfused_attention": {"dropout_attention": "xla"}, "flax_dropout": {"dropout": "flax"},
                "separate_stem_pool": {"stem_pool": "separate"}, "direct_stem": {"stem_conv": "direct"}}


def _import_jaxact(root: Path):
    sys.path.insert(0, str(root))
    import jaxact

    if Path(jaxact.__file__).resolve().parents[1] != root.resolve():
        raise SystemExit(f"imported jaxact from {jaxact.__file__}, expected under {root}")
    from jaxact.models import act, resnet, train

    return act, resnet, train


def _setup(args, root: Path, kernels=None):
    import jax

    act, resnet, train = _import_jaxact(root)
    extra = TINY if args.tiny else {}
    if hasattr(act, "resolve_kernels"):  # the baseline code (--baseline-root) predates kernel configs
        extra = {**extra, "kernels": dict(kernels or {})}
    config = act.ACTConfig(state_dim=6, action_dim=6, image_keys=CAMERA_KEYS,
                           image_shapes=(args.image_size, args.image_size), compute_dtype=args.dtype, **extra)
    if hasattr(act, "resolve_kernels"):
        config = act.resolve_kernels(config, devices=jax.local_devices()[:1])
    dataset_stats = {"observation.state": {"mean": np.zeros(6), "std": np.full(6, 30.0)},
                     "action": {"mean": np.zeros(6), "std": np.full(6, 30.0)}}
    # The baseline code (--baseline-root) predates the model interface (act.init / act.loss).
    make_stats = getattr(act, "dataset_norm_stats", None) or getattr(act, "act_norm_stats")
    norm_stats = make_stats(dataset_stats, config)
    rng = np.random.default_rng(0)
    s = config.chunk_size
    batch = {"observation.state": rng.normal(0, 30, (args.batch, 6)).astype(np.float32),
             "action": rng.normal(0, 30, (args.batch, s, 6)).astype(np.float32),
             "action_is_pad": np.broadcast_to(np.arange(s) >= int(0.8 * s), (args.batch, s)).copy()}
    for key in CAMERA_KEYS:
        batch[key] = rng.integers(0, 256, (args.batch, *args.image_size, 3), dtype=np.uint8)
    return jax, act, resnet, train, config, norm_stats, batch


def _time(fn, state, args, *extra):
    import jax

    for _ in range(args.warmup):
        state = fn(state, *extra)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(args.steps):
        state = fn(state, *extra)
    jax.block_until_ready(state)
    return 1e3 * (time.perf_counter() - start) / args.steps, state


def _peak_memory(jax) -> int | None:
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _classify(name: str) -> str:
    lower = name.lower()
    if "select_and_scatter" in lower or "select-and-scatter" in lower:
        return "select_and_scatter"
    if "flash" in lower or "fmha" in lower or "sdpa" in lower or "attention" in lower:
        return "attention_kernels"
    if any(k in lower for k in ("conv", "xmma", "cudnn", "implicit", "dgrad", "wgrad", "fprop")):
        return "conv_cudnn"
    if any(k in lower for k in ("gemm", "cutlass", "nvjet", "cublas", "matmul")):
        return "gemm"
    if "reduce" in lower or "reduction" in lower:
        return "reduce_fusion"
    if "fusion" in lower or "loop" in lower:
        return "elementwise_fusion"
    if "memcpy" in lower or "memset" in lower or "copy" in lower:
        return "copy"
    return "other"


def _trace_summary(run_steps, steps: int, trace_dir: str, dump_dir: str | None = None,
                   table_name: str = "act_step_kernels.json", return_table: bool = False) -> dict:
    """Device time per step by kernel class and the 25 costliest kernels, from a jax.profiler trace.

    ``dump_dir``: also write every kernel as ``[name, ms per step, calls per step]`` to ``table_name`` there;
    ``return_table``: also return that table under ``"kernel_table"``.
    """
    import glob

    import jax
    from jax.profiler import ProfileData

    with jax.profiler.trace(trace_dir):
        run_steps()
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
    data = ProfileData.from_file(files[-1])
    kernels: dict[str, list[float]] = {}
    ops: dict[str, float] = {}
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            if line.name.startswith("Stream") or line.name.startswith("XLA Ops"):
                target_ops = line.name.startswith("XLA Ops")
                for event in line.events:
                    if target_ops:
                        ops[event.name] = ops.get(event.name, 0.0) + event.duration_ns
                    else:
                        entry = kernels.setdefault(event.name, [0.0, 0])
                        entry[0] += event.duration_ns
                        entry[1] += 1
    by_class: dict[str, float] = {}
    for name, (ns, _) in kernels.items():
        by_class[_classify(name)] = by_class.get(_classify(name), 0.0) + ns
    per_step = lambda ns: round(ns / steps / 1e6, 4)  # noqa: E731
    table = [[name, per_step(ns), count / steps] for name, (ns, count) in
             sorted(kernels.items(), key=lambda kv: -kv[1][0])]
    if dump_dir:  # every kernel, for offline attribution against the dumped HLO
        Path(dump_dir).mkdir(parents=True, exist_ok=True)
        (Path(dump_dir) / table_name).write_text(json.dumps(table))
    top = sorted(kernels.items(), key=lambda kv: -kv[1][0])[:25]
    top_ops = sorted(ops.items(), key=lambda kv: -kv[1])[:25]
    summary = {"device_ms_per_step_total": per_step(sum(v[0] for v in kernels.values())),
            "device_ms_per_step_by_class": {k: per_step(v) for k, v in sorted(by_class.items(), key=lambda kv: -kv[1])},
            "top_kernels_ms_per_step": [[name[:120], per_step(ns), count // steps] for name, (ns, count) in top],
            "top_hlo_ops_ms_per_step": [[name[:120], per_step(ns)] for name, ns in top_ops]}
    if return_table:
        summary["kernel_table"] = table
    return summary


def _model(act, train, config, norm_stats):
    """(variables, loss_fn) of ACT: the model interface, or the older code's init_act / act_loss_fn."""
    import functools

    import jax

    if hasattr(act, "init_act"):
        params, constants = act.init_act(jax.random.key(0), config)
        return {"params": params, "constants": constants}, train.act_loss_fn(config, norm_stats)
    from jaxact.models.normalize import with_norm_stats

    variables = with_norm_stats(act.init(jax.random.key(0), config), norm_stats)
    return variables, functools.partial(act.loss, config=config)


def run_train_step(args, part: str) -> dict:
    root = Path(args.baseline_root) if part == "baseline" else REPO
    jax, act, resnet, train, config, norm_stats, host_batch = _setup(args, root, KERNEL_PARTS.get(part))
    if part == "optax_norm":
        import optax

        if hasattr(train, "step"):  # the train package: the step reads its own module's global_norm
            train.step.global_norm = optax.global_norm
        else:
            train.global_norm = optax.global_norm
    if part == "xla_attention":
        import jax.numpy as jnp

        from jaxact.models.kernels import attention

        def stored_mask_attention(q, k, v, key_mask, seed, rate):
            key = jax.random.wrap_key_data(jnp.concatenate([seed, seed]), impl="rbg")
            keep = jax.random.bernoulli(key, 1.0 - rate, (q.shape[0], q.shape[2], q.shape[1], k.shape[1]))
            return attention.reference_attention(q, k, v, key_mask, keep, rate)

        attention.attention = stored_mask_attention
    if part == "no_attn_dropout":
        class NoProbabilityDropout(act.MultiheadAttention):
            def __post_init__(self):
                object.__setattr__(self, "dropout", 0.0)
                super().__post_init__()

        act.MultiheadAttention = NoProbabilityDropout
    variables, loss_fn = _model(act, train, config, norm_stats)
    params = variables["params"]
    if part == "flat_params":
        params, loss_fn = flat_parameters(train, params, loss_fn)
    train_config = train.TrainConfig.act_study(compute_dtype=args.dtype, batch_size=args.batch)
    optimizer = train.make_optimizer(train_config)
    if part == "flat_adam":  # the preset's clip, then one AdamW over the params flattened into one vector
        optimizer = flat_adamw(train, train_config)
    step = train.make_train_step(loss_fn, optimizer,
                                 mesh=train.make_mesh(data_parallel=False), compute_dtype=args.dtype)
    if part == "param_norm_metric":  # the library's step, then the new params' norm, in one program
        library_step = step.jitted

        def step_with_param_norm(state, batch):
            new_state, metrics = library_step(state, batch)
            return new_state, {**metrics, "param_norm": train.global_norm(new_state.params)}

        step.jitted = jax.jit(step_with_param_norm, donate_argnums=(0,))
    state = step.place_state(train.create_train_state({**variables, "params": params}, optimizer, 0))
    batch = step.place_batch(host_batch)
    start = time.perf_counter()
    compiled = step.jitted.lower(state, batch).compile()
    compile_s = time.perf_counter() - start
    if args.dump_dir and part in ("new", "direct_stem"):  # the optimised HLO: maps trace kernel names to source ops
        import gzip

        Path(args.dump_dir).mkdir(parents=True, exist_ok=True)
        with gzip.open(Path(args.dump_dir) / f"act_step_{part}.hlo.txt.gz", "wt") as f:
            f.write(compiled.as_text())

    def one(carry, b):
        new_state, metrics = compiled(carry[0], b)
        return new_state, metrics

    ms, (state, metrics) = _time(one, (state, None), args, batch)
    kernels = dataclasses.asdict(config.kernels) if hasattr(config, "kernels") else None
    result = {"part": part, "kernels": kernels, "train_step_ms": ms, "train_steps_per_s": 1e3 / ms, "compile_s": compile_s,
              "loss": float(metrics["loss"]), "peak_memory_bytes": _peak_memory(jax)}
    if part == "new" and not args.no_trace:
        holder = {"state": state}

        def run_steps():
            s = holder["state"]
            for _ in range(args.trace_steps):
                s, m = compiled(s, batch)
            jax.block_until_ready((s, m))
            holder["state"] = s

        try:
            result["trace"] = _trace_summary(run_steps, args.trace_steps, "/tmp/act_profile_trace", args.dump_dir)
        except Exception as err:  # the timing above stands; say why the trace is missing
            result["trace_error"] = f"{type(err).__name__}: {err}"[:500]
    return result


def flat_adamw(train, config):
    """The library's optimizer preset with its AdamW wrapped in ``optax.flatten`` (moments as one flat vector):
    the same clip (first in the chain, taking the step's grad norm) and the same AdamW constants."""
    import optax

    if config.backbone_lr != config.lr or config.optimizer != "adamw":
        raise SystemExit("flat_adam: built for the ACT preset (one learning rate, AdamW)")
    b1, b2 = config.betas
    adamw = optax.adamw(config.lr, b1=b1, b2=b2, eps=config.adam_eps, weight_decay=config.weight_decay)
    return optax.chain(train.clip_by_global_norm_torch(config.grad_clip_norm, first_in_chain=True),
                       optax.flatten(adamw))


def flat_parameters(train, params, loss_fn):
    """(params as {group: one fp32 vector} per learning-rate group (backbone / default), ``loss_fn`` over that
    layout): the loss slices the vectors back into the model's tree (static slices + reshapes) inside the step,
    so the library's train step casts, clips and updates one vector per group."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree.flatten(params)
    labels = treedef.flatten_up_to(train.backbone_labels(params))
    groups = {g: [i for i, label in enumerate(labels) if label == g] for g in ("backbone", "default")}
    groups = {g: idx for g, idx in groups.items() if idx}
    flat = {g: jnp.concatenate([jnp.ravel(leaves[i]).astype(jnp.float32) for i in idx]) for g, idx in groups.items()}

    def unravel(flat):
        out = [None] * len(leaves)
        for g, idx in groups.items():
            offset = 0
            for i in idx:
                out[i] = flat[g][offset:offset + leaves[i].size].reshape(leaves[i].shape)
                offset += leaves[i].size
        return treedef.unflatten(out)

    def flat_loss_fn(variables, batch, rng, train_mode):
        return loss_fn(dict(variables, params=unravel(variables["params"])), batch, rng, train_mode)

    return flat, flat_loss_fn


def run_parts(args) -> dict:
    jax, act, resnet, train, config, norm_stats, host_batch = _setup(args, REPO)
    import jax.numpy as jnp

    dtype = jnp.dtype(args.dtype)
    variables = act.init(jax.random.key(0), config)
    params, constants = variables["params"], variables["constants"]
    backbone = {"params": jax.tree.map(lambda x: x.astype(dtype), params["backbone"]),
                "constants": constants["backbone"]}
    images = jnp.asarray(np.concatenate([host_batch[k] for k in CAMERA_KEYS]), jnp.uint8)
    model = resnet.ResNet18(dtype=dtype)

    def backbone_loss(p, x):
        features = model.apply({"params": p, "constants": backbone["constants"]}, x.astype(dtype))
        return jnp.mean(features.astype(jnp.float32))

    grad_fn = jax.jit(jax.grad(backbone_loss))

    def backbone_step(g, x):
        return grad_fn(backbone["params"], x)

    out = {"part": "parts"}
    start = time.perf_counter()
    jax.block_until_ready(grad_fn(backbone["params"], images))
    out["backbone_compile_s"] = time.perf_counter() - start
    out["backbone_fwd_bwd_ms"], _ = _time(backbone_step, None, args, images)
    out["backbone_images"] = list(images.shape)

    train_config = train.TrainConfig.act_study(compute_dtype=args.dtype, batch_size=args.batch)
    optimizer = train.make_optimizer(train_config)
    fp32 = jax.tree.map(lambda x: x.astype(jnp.float32), params)
    opt_state = optimizer.init(fp32)
    grads = jax.tree.map(lambda x: 1e-3 * jnp.ones_like(x), fp32)

    def update(carry, g):
        p, s = carry
        u, s = optimizer.update(g, s, p)
        return (jax.tree.map(lambda a, b: a + b, p, u), s)

    update_donated = jax.jit(update, donate_argnums=0)
    out["optimizer_ms"], _ = _time(update_donated, (fp32, opt_state), args, grads)
    out["optimizer_leaves"] = len(jax.tree.leaves(fp32))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=PARTS, choices=PARTS)
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--image-size", type=int, nargs=2, default=(480, 640))
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--trace-steps", type=int, default=5)
    parser.add_argument("--no-trace", action="store_true")
    parser.add_argument("--baseline-root", default=str(REPO / ".baseline"))
    parser.add_argument("--budget-s", type=float, default=270.0, help="start no part after this many seconds")
    parser.add_argument("--child-timeout-s", type=float, default=240.0, help="kill a part after this long")
    parser.add_argument("--dump-dir", help="write the optimised HLO of the step and the full kernel table here")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    raw = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(raw)
    args.image_size = tuple(args.image_size)
    if args.tiny:
        args.image_size = (48, 64) if args.image_size == (480, 640) else args.image_size
        args.batch, args.steps, args.warmup, args.trace_steps = 2, 2, 1, 1
    if args.child:
        result = run_parts(args) if args.child == "parts" else run_train_step(args, args.child)
        import jax

        result.update(device=jax.local_devices()[0].device_kind, jax=jax.__version__, dtype=args.dtype,
                      batch=args.batch, image_size=list(args.image_size), tiny=bool(args.tiny))
        print(json.dumps(result), flush=True)
        return 0
    start = time.perf_counter()
    passthrough = [a for a in raw if a not in args.parts and a != "--parts"]
    for part in args.parts:
        elapsed = time.perf_counter() - start
        if part == "baseline" and not (Path(args.baseline_root) / "jaxact").is_dir():
            print(json.dumps({"part": part, "skipped": f"no baseline code at {args.baseline_root}/jaxact"}), flush=True)
            continue
        if elapsed > args.budget_s:
            print(json.dumps({"part": part, "skipped": f"budget: {elapsed:.0f} s > {args.budget_s:.0f} s"}), flush=True)
            continue
        try:
            child = subprocess.run([sys.executable, __file__, *passthrough, "--child", part], capture_output=True,
                                   text=True, timeout=args.child_timeout_s)
        except subprocess.TimeoutExpired:
            print(json.dumps({"part": part, "error": f"timed out after {args.child_timeout_s:.0f} s"}), flush=True)
            continue
        lines = [line for line in child.stdout.splitlines() if line.startswith("{")]
        if child.returncode or not lines:
            print(json.dumps({"part": part, "error": f"exit {child.returncode}", "stderr": child.stderr[-1500:]}),
                  flush=True)
        else:
            record = json.loads(lines[-1])
            record["wall_s"] = round(time.perf_counter() - start - elapsed, 1)
            print(json.dumps(record), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
