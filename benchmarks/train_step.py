"""ACT training-step and inference benchmark: jaxact (fp32 and bf16) and, with --lerobot, LeRobot's PyTorch ACT.

    python benchmarks/train_step.py                  # default ACT, batch 8, two 480x640 cameras, on the GPU
    python benchmarks/train_step.py --lerobot        # + LeRobot 0.6 ACTPolicy (torch, fp32; TF32 on and off)
    python benchmarks/train_step.py --lerobot --lerobot-python /venvs/lerobot/bin/python   # torch elsewhere
    python benchmarks/train_step.py --tiny           # CPU smoke check (tiny model, 48x64 images, few steps)
    python benchmarks/train_step.py --devices 1 2 4 8 --dtypes bfloat16   # data-parallel scaling on one host
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/train_step.py --tiny --devices 1 2 4

Prints one JSON line. For each jaxact dtype: train steps/s (after warm-up, ``block_until_ready`` on the final
state), peak device memory (``device.memory_stats()``), model FLOPs per step from the compiled step's
``cost_analysis()``, MFU = FLOPs x steps/s / the card's peak (dense bf16 tensor-core peak for bf16; TF32 peak for
fp32, which XLA and LeRobot's default TF32 use on Ampere/Hopper), and ``predict_chunk`` latency at batch 1
(p50/p90, host numpy in -> host numpy out, as a robot loop calls it; and p50 with the observation already on
the device, which leaves out the host work and the copies). The jaxact step is
``jaxact.models.train.make_train_step`` (LeRobot's optimizer preset: clip 10 + AdamW 1e-5, wd 1e-4) over
``--devices`` GPUs (data parallel; global batch = batch x devices). LeRobot's step is ``lerobot-train``'s
update: forward (with its ``.item()`` loss reads), backward, ``clip_grad_norm_(10)``, AdamW step, zero_grad,
on normalised inputs of the same shapes, with TF32 on (lerobot-train's default) and off.

Scaling (``--devices 1 2 4 ...``, each count capped at the local device count): the same per-device batch at
every count (weak scaling), so the ideal is constant steps/s. Per count and dtype: steps/s, global samples/s,
samples/s per device, and efficiency = samples/s at N / (N x samples/s at the smallest count) (= steps/s at N /
steps/s at 1 when the smallest count is 1).

One invocation runs everything on the same GPU, one after the other, each part in a fresh child process (so
each peak-memory counter starts at zero and torch's and jax's CUDA libraries never share a process); the
parent only collects the JSON. Nothing is downloaded (random backbone weights: speed does not depend on them).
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# Allocate on demand (JAX would otherwise reserve 75% of the GPU, leaving torch little in a --lerobot run).
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never reach the network

# Dense peak FLOP/s by device kind (no sparsity): (bf16 tensor core, tf32 tensor core). H100 SXM / H200 share them.
PEAK_FLOPS = {
    "H100": (989.4e12, 494.7e12),
    "H200": (989.4e12, 494.7e12),
    "A100": (312e12, 156e12),
}


def peak_flops(device_kind: str, dtype: str) -> float | None:
    for name, (bf16, tf32) in PEAK_FLOPS.items():
        if name in device_kind:
            if "PCIe" in device_kind and name == "H100":
                bf16, tf32 = 756e12, 378e12
            return bf16 if dtype == "bfloat16" else tf32
    return None


def make_batch(rng: np.random.Generator, config, batch_size: int, image_size: tuple[int, int]) -> dict:
    """A raw-unit training batch: degrees-like state/actions, uint8 images, the last 20% of each chunk padded."""
    s = config.chunk_size
    batch = {
        "observation.state": rng.normal(0, 30, (batch_size, config.state_dim)).astype(np.float32),
        "action": rng.normal(0, 30, (batch_size, s, config.action_dim)).astype(np.float32),
        "action_is_pad": np.broadcast_to(np.arange(s) >= int(0.8 * s), (batch_size, s)).copy(),
    }
    for key in config.image_keys:
        batch[key] = rng.integers(0, 256, (batch_size, *image_size, 3), dtype=np.uint8)
    return batch


def cost_flops(compiled) -> float | None:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else None
    if not analysis:
        return None
    flops = analysis.get("flops")
    return float(flops) if flops is not None and flops > 0 else None


def peak_memory_bytes(device) -> int | None:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats:
        return None
    return int(stats.get("peak_bytes_in_use", stats.get("bytes_in_use", 0))) or None


def benchmark_config(image_size: tuple[int, int], tiny: bool, dtype: str = "float32", kernels=None):
    """The benchmarked ACT (LeRobot defaults, or TINY_OVERRIDES; two cameras of ``image_size``; ``kernels``: fields
    of its KernelConfig, the rest "auto": resolve them with ``act.resolve_kernels`` for the devices that run it, as
    the pipeline does) and its norm stats."""
    from jaxact.models import act

    config = act.ACTConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM, image_keys=CAMERA_KEYS,
                           image_shapes=(image_size, image_size), compute_dtype=dtype, kernels=dict(kernels or {}),
                           **(TINY_OVERRIDES if tiny else {}))
    norm_stats = act.dataset_norm_stats({"observation.state": {"mean": np.zeros(6), "std": np.full(6, 30.0)},
                                     "action": {"mean": np.zeros(6), "std": np.full(6, 30.0)}}, config)
    return config, norm_stats


def benchmark_train_step(config, norm_stats: dict, dtype: str, global_batch: int, num_devices: int, optimizer=None):
    """(step, optimizer) of the study's ACT recipe in ``dtype``, data parallel over the first ``num_devices``
    (``optimizer``: another optax optimizer instead of the preset's)."""
    import functools

    import jax
    from jax.sharding import Mesh

    from jaxact.models import act
    from jaxact.models.train import DATA_AXIS, TrainConfig, make_optimizer, make_train_step

    del norm_stats  # in the variables (benchmark_variables)
    mesh = Mesh(np.asarray(jax.local_devices()[:num_devices]), (DATA_AXIS,))
    if optimizer is None:
        optimizer = make_optimizer(TrainConfig.act_study(compute_dtype=dtype, batch_size=global_batch))
    loss_fn = functools.partial(act.loss, config=config)
    return make_train_step(loss_fn, optimizer, mesh=mesh, compute_dtype=dtype), optimizer


def benchmark_variables(config, norm_stats: dict) -> dict:
    """Random ACT variables of ``config`` with ``norm_stats`` attached."""
    import jax

    from jaxact.models import act
    from jaxact.models.normalize import with_norm_stats

    return with_norm_stats(act.init(jax.random.key(0), config), norm_stats)


def bench_jaxact(args, config, dtype: str, norm_stats: dict, num_devices: int) -> dict:
    import jax

    from jaxact.models import act
    from jaxact.models.train import create_train_state

    devices = jax.local_devices()[:num_devices]
    cfg = act.resolve_kernels(dataclasses.replace(config, compute_dtype=dtype), devices=devices)
    variables = benchmark_variables(cfg, norm_stats)
    step, optimizer = benchmark_train_step(cfg, norm_stats, dtype, args.batch * num_devices, num_devices)
    state = step.place_state(create_train_state(variables, optimizer, seed=0))
    rng = np.random.default_rng(0)
    batch = step.place_batch(make_batch(rng, cfg, args.batch * num_devices, args.image_size))

    compile_start = time.perf_counter()
    compiled = step.jitted.lower(state, batch).compile()
    compile_s = time.perf_counter() - compile_start
    flops = cost_flops(compiled)
    for _ in range(args.warmup):
        state, metrics = compiled(state, batch)
    jax.block_until_ready((state, metrics))
    start = time.perf_counter()
    for _ in range(args.steps):
        state, metrics = compiled(state, batch)
    jax.block_until_ready((state, metrics))
    elapsed = time.perf_counter() - start
    steps_per_s = args.steps / elapsed
    result = {
        "train_steps_per_s": steps_per_s,
        "train_step_ms": 1e3 * elapsed / args.steps,
        "compile_s": compile_s,
        "loss": float(metrics["loss"]),
        "kernels": dataclasses.asdict(cfg.kernels),
        "flops_per_step": flops,
        "peak_memory_bytes": peak_memory_bytes(devices[0]),
    }
    peak = peak_flops(devices[0].device_kind, dtype)
    if flops and peak:
        # One device: the step's FLOPs over the card's peak. Several: XLA's SPMD module (and its cost analysis)
        # is per device, so the same ratio is the per-device utilisation; said so in the key.
        key = "mfu" if len(devices) == 1 else "mfu_per_device_assuming_per_device_cost_analysis"
        result[key] = flops * steps_per_s / peak
        result["mfu_peak_flops_per_device"] = peak
    result["num_devices"] = num_devices
    if not args.no_predict and num_devices == min(args.devices):
        try:  # the train-step figures above stand even if inference fails on this stack
            result.update(bench_predict(args, cfg, variables, norm_stats))
        except Exception as err:
            result["predict_error"] = f"{type(err).__name__}: {str(err)[:400]}"
    return result


def latency_ms(fn, calls: int, warmup: int = 5) -> dict:
    """p50 / p90 wall ms of ``fn()`` over ``calls`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    latencies = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        latencies.append(time.perf_counter() - start)
    ms = 1e3 * np.asarray(latencies)
    return {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90))}


def predict_latencies(policy, obs: dict, calls: int) -> dict:
    """``predict_chunk`` as a robot loop calls it (host numpy in, host numpy out), and the same jitted chunk on an
    observation already on the device: the gap is the host work and the copies (camera frames in, chunk out)."""
    import jax

    device_obs = jax.device_put(policy._model_inputs(obs))
    return {"host_in_out": latency_ms(lambda: policy.predict_chunk(obs), calls),
            "device_resident": latency_ms(
                lambda: policy._jit_chunk(policy.params, device_obs).block_until_ready(), calls)}


def bench_predict(args, cfg, variables, norm_stats) -> dict:
    from jaxact.models import registry

    policy = registry.build_policy("act", cfg, variables, norm_stats)
    rng = np.random.default_rng(1)
    obs = {k: v for k, v in make_batch(rng, cfg, 1, args.image_size).items() if k.startswith("observation.")}
    latencies = predict_latencies(policy, obs, args.predict_calls)
    return {"predict_chunk_b1_ms_p50": latencies["host_in_out"]["p50_ms"],
            "predict_chunk_b1_ms_p90": latencies["host_in_out"]["p90_ms"],
            "predict_chunk_b1_device_resident_ms_p50": latencies["device_resident"]["p50_ms"]}


# The --tiny model, as ACTConfig overrides shared by the jaxact and the LeRobot side (both default otherwise).
TINY_OVERRIDES = dict(dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=2, n_vae_encoder_layers=2,
                      chunk_size=10, n_action_steps=10)
CAMERA_KEYS = ("observation.images.top", "observation.images.wrist")
STATE_DIM = ACTION_DIM = 6


def bench_lerobot(args, tf32: bool) -> dict:
    """LeRobot's ACTPolicy with LeRobot's own ACTConfig defaults (+ TINY_OVERRIDES with --tiny); no jax needed."""
    try:
        import torch
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.act.configuration_act import ACTConfig as LeRobotACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy
    except ImportError as err:
        raise SystemExit(f"--lerobot needs torch and lerobot importable in this Python ({err})") from None
    if not torch.cuda.is_available() and not args.tiny:
        raise SystemExit("--lerobot: torch sees no CUDA device; compare on the same GPU (or use --tiny on CPU)")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    torch.backends.cudnn.benchmark = True  # as lerobot-train sets it
    h, w = args.image_size
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))}
    for key in CAMERA_KEYS:
        inputs[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
    # Random backbone weights (nothing is downloaded; speed does not depend on the values).
    overrides = dict(TINY_OVERRIDES if args.tiny else {}, pretrained_backbone_weights=None)
    lr_config = LeRobotACTConfig(input_features=inputs,
                                 output_features={"action": PolicyFeature(type=FeatureType.ACTION,
                                                                          shape=(ACTION_DIM,))},
                                 device=device, push_to_hub=False, **overrides)
    policy = ACTPolicy(lr_config).to(device)
    policy.train()
    optimizer_config = lr_config.get_optimizer_preset()
    optimizer = optimizer_config.build(policy.get_optim_params())
    generator = torch.Generator().manual_seed(0)
    b, s = args.batch, lr_config.chunk_size
    batch = {"observation.state": torch.randn(b, STATE_DIM, generator=generator),
             "action": torch.randn(b, s, ACTION_DIM, generator=generator),
             "action_is_pad": (torch.arange(s) >= int(0.8 * s)).expand(b, s).clone()}
    for key in CAMERA_KEYS:
        batch[key] = torch.randn(b, 3, h, w, generator=generator)
    batch = {k: v.to(device) for k, v in batch.items()}

    def update():
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), optimizer_config.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(args.warmup):
        update()
    sync()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    for _ in range(args.steps):
        update()
    sync()
    elapsed = time.perf_counter() - start
    result = {"train_steps_per_s": args.steps / elapsed, "train_step_ms": 1e3 * elapsed / args.steps,
              "tf32": tf32, "torch": torch.__version__, "device": torch.cuda.get_device_name() if device == "cuda"
              else "cpu", "params": sum(p.numel() for p in policy.parameters())}
    if device == "cuda":
        result["peak_memory_bytes"] = int(torch.cuda.max_memory_allocated())
    try:
        import lerobot

        result["lerobot"] = lerobot.__version__
    except AttributeError:
        pass
    del policy, optimizer
    if device == "cuda":
        torch.cuda.empty_cache()
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="CPU smoke check: tiny model, 48x64, 2 steps")
    parser.add_argument("--batch", type=int, default=8, help="batch per device (LeRobot's default 8)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--steps", type=int, default=50, help="timed steps")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--dtypes", nargs="+", default=("float32", "bfloat16"), choices=("float32", "bfloat16"))
    parser.add_argument("--devices", type=int, nargs="+", default=(1,),
                        help="data-parallel device counts, each timed in its own process (global batch = batch x N)")
    parser.add_argument("--predict-calls", type=int, default=100)
    parser.add_argument("--no-predict", action="store_true")
    parser.add_argument("--lerobot", action="store_true", help="also time LeRobot's ACTPolicy (torch) here")
    parser.add_argument("--lerobot-only", action="store_true",
                        help="time only LeRobot's ACTPolicy (no jax import; for an environment without jaxact)")
    parser.add_argument("--lerobot-python", help="the Python that has torch + lerobot (default: this one)")
    parser.add_argument("--in-process", action="store_true",
                        help="run the jaxact dtypes in this process (their peak memory then accumulates)")
    parser.add_argument("--stem", choices=("space_to_depth", "direct"),
                        help="how ResNet-18's 7x7/2 stem conv runs (default: the library's, KernelConfig.stem_conv)")
    parser.add_argument("--unfused-attention", action="store_true",
                        help="train with the XLA attention (KernelConfig(dropout_attention='xla')): the A/B of the "
                             "fused one")
    parser.add_argument("--child-dtype", help=argparse.SUPPRESS)  # one jaxact dtype in a fresh process
    parser.add_argument("--child-devices", type=int, help=argparse.SUPPRESS)  # ... on this many devices
    raw_argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(raw_argv)
    args.image_size = tuple(args.image_size)
    if args.tiny:
        if args.image_size == (480, 640):
            args.image_size = (48, 64)
        args.batch, args.steps, args.warmup, args.predict_calls = 2, 2, 1, 3
    if any(n < 1 for n in args.devices):
        parser.error(f"--devices: counts must be >= 1, got {args.devices}")
    args.devices = sorted(set(args.devices))
    if args.lerobot_only:  # a child (or a torch-only environment): no jax import
        print(json.dumps({"tf32_on": bench_lerobot(args, tf32=True), "tf32_off": bench_lerobot(args, tf32=False)}))
        return 0
    if args.child_dtype:
        print(json.dumps(bench_jaxact_child(args, args.child_dtype, args.child_devices or args.devices[0])))
        return 0
    passthrough = [a for a in raw_argv if a not in ("--lerobot", "--in-process")]
    by_devices: dict[int, dict[str, dict]] = {}
    for count in args.devices:
        if args.in_process:
            by_devices[count] = {dtype: bench_jaxact_child(args, dtype, count) for dtype in args.dtypes}
        else:
            by_devices[count] = {
                dtype: run_child(sys.executable, passthrough + ["--child-dtype", dtype, "--child-devices", str(count)],
                                 f"jaxact {dtype} on {count} device(s)")
                for dtype in args.dtypes}
    skipped = {n: r[args.dtypes[0]]["skipped"] for n, r in by_devices.items() if "skipped" in r[args.dtypes[0]]}
    measured = {n: r for n, r in by_devices.items() if n not in skipped}
    if not measured:
        raise SystemExit(f"--devices {args.devices}: {next(iter(skipped.values()))}")
    shared = ("device", "platform", "jax", "config", "local_devices")
    base_count = min(measured)
    first = measured[base_count][args.dtypes[0]]
    out = {
        "benchmark": "act_train_step",
        "tiny_smoke_check": bool(args.tiny),
        **{key: first[key] for key in shared},
        "devices": base_count if len(measured) == 1 else sorted(measured),
        "timed_steps": args.steps,
        "jaxact": {dtype: {k: v for k, v in r.items() if k not in shared}
                   for dtype, r in measured[base_count].items()},
    }
    if len(args.devices) > 1:
        out["jaxact_by_devices"] = {str(n): {d: {k: v for k, v in r.items() if k not in shared}
                                             for d, r in results.items()} for n, results in measured.items()}
        out["scaling"] = scaling_table(measured, args.batch, base_count)
    if skipped:
        out["skipped_device_counts"] = {str(n): why for n, why in skipped.items()}
    if args.lerobot:
        out["lerobot"] = run_child(args.lerobot_python or sys.executable, passthrough + ["--lerobot-only"], "LeRobot")
        if out["lerobot"]["tf32_on"]["params"] != out["config"]["params"]:
            raise SystemExit(f"LeRobot's model has {out['lerobot']['tf32_on']['params']} parameters, jaxact's "
                             f"{out['config']['params']}: not the same model")
        for mode in ("tf32_on", "tf32_off"):
            base = out["lerobot"][mode]["train_steps_per_s"]
            out[f"speedup_vs_lerobot_{mode}"] = {d: r["train_steps_per_s"] / base for d, r in out["jaxact"].items()}
    print(json.dumps(out))
    return 0


def scaling_table(measured: dict[int, dict[str, dict]], batch_per_device: int, base_count: int) -> dict:
    """Per dtype, one row per device count: steps/s, global and per-device samples/s, weak-scaling efficiency."""
    table = {}
    for dtype in next(iter(measured.values())):
        base = measured[base_count][dtype]["train_steps_per_s"] * batch_per_device  # samples/s per device there
        rows = []
        for count in sorted(measured):
            steps_per_s = measured[count][dtype]["train_steps_per_s"]
            samples_per_s = steps_per_s * batch_per_device * count
            rows.append({"devices": count, "global_batch": batch_per_device * count, "train_steps_per_s": steps_per_s,
                         "samples_per_s": samples_per_s, "samples_per_s_per_device": samples_per_s / count,
                         "efficiency": samples_per_s / (count * base)})
        table[dtype] = rows
    return table


def run_child(python: str, argv: list[str], what: str) -> dict:
    """Run this script in a fresh process; its last stdout line is its JSON result."""
    child = subprocess.run([python, str(Path(__file__).resolve()), *argv], capture_output=True, text=True)
    lines = [line for line in child.stdout.splitlines() if line.startswith("{")]
    if child.returncode != 0 or not lines:
        raise SystemExit(f"{what} benchmark failed (exit {child.returncode}):\n{child.stderr[-4000:]}")
    result = json.loads(lines[-1])
    # Each part as soon as it is measured (a run cut short by a time limit keeps what it finished); the summary
    # line at the end is the one to quote.
    print(json.dumps({"benchmark": "act_train_step_part", "part": what, **result}), flush=True)
    return result


def bench_jaxact_child(args, dtype: str, num_devices: int) -> dict:
    import jax

    if num_devices > jax.local_device_count():
        return {"skipped": f"{num_devices} devices asked, {jax.local_device_count()} local "
                           f"{jax.local_devices()[0].device_kind} device(s)"}

    from jaxact.models import act

    args.kernels = {}
    if args.stem:
        args.kernels["stem_conv"] = args.stem
    if args.unfused_attention:
        args.kernels["dropout_attention"] = "xla"
    config, norm_stats = benchmark_config(args.image_size, args.tiny, kernels=args.kernels)
    device = jax.local_devices()[0]
    result = bench_jaxact(args, config, dtype, norm_stats, num_devices)
    result.update(local_devices=jax.local_device_count(), device=device.device_kind, platform=device.platform, jax=jax.__version__, config={
        "dim_model": config.dim_model, "chunk_size": config.chunk_size, "cameras": len(config.image_keys),
        "image_size": list(args.image_size), "batch_per_device": args.batch, "params": act.count_params(config)})
    return result


if __name__ == "__main__":
    sys.exit(main())
