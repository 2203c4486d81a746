"""ACT ``predict_chunk`` latency at batch 1, and where it goes: an A/B of the cuDNN attention path, and the same
jitted chunk with the observation already on the device (no host -> device copy, no device -> host copy).

    python benchmarks/predict_latency.py            # default ACT (bf16 compute), two 480x640 cameras, on the GPU
    python benchmarks/predict_latency.py --tiny     # CPU smoke check

Variants, each a ``KernelConfig`` of the policy: ``default`` (the library's choice: "auto", resolved for this
device; at batch 1 the XLA path, ``cudnn_min_batch=2``), ``cudnn`` (``attention="cudnn", cudnn_min_batch=1``)
and ``xla`` (``attention="xla"``). Prints one JSON line per variant, with the kernels its policy runs, then a
summary line. Each variant is a fresh ``Policy`` (a fresh jit).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from train_step import benchmark_config, make_batch, predict_latencies  # noqa: E402  (benchmarks/ is on sys.path when run)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    args = parser.parse_args(argv)

    import jax

    from jaxact.models import act, registry
    from jaxact.models.kernels import KernelConfig, KernelConfigError

    image_size = (48, 64) if args.tiny else (480, 640)
    config, norm_stats = benchmark_config(image_size, args.tiny)
    config = dataclasses.replace(config, compute_dtype=args.dtype)
    variables = act.init(jax.random.key(0), config)
    obs = {k: v for k, v in make_batch(np.random.default_rng(1), config, 1, image_size).items()
           if k.startswith("observation.")}

    device = jax.local_devices()[0]
    results = {}
    variants = {"default": KernelConfig(), "cudnn": KernelConfig(attention="cudnn", cudnn_min_batch=1),
                "xla": KernelConfig(attention="xla")}
    for variant, kernels in variants.items():
        try:  # the policy resolves "auto" for this device; an explicit cuDNN it cannot run falls back to XLA
            policy = registry.build_policy("act", dataclasses.replace(config, kernels=kernels), variables, norm_stats)
        except KernelConfigError as err:
            print(json.dumps({"benchmark": "predict_latency", "variant": variant, "skipped": str(err)}), flush=True)
            continue
        results[variant] = predict_latencies(policy, obs, args.calls)
        line = {"benchmark": "predict_latency", "variant": variant, "dtype": args.dtype, **results[variant],
                "kernels": dataclasses.asdict(policy.model_config.kernels),
                "device": device.device_kind, "jax": jax.__version__, "tiny": args.tiny}
        print(json.dumps(line), flush=True)
    print(json.dumps({"benchmark": "predict_latency_summary", "device": device.device_kind,
                      **{f"{variant}_p50_ms": results[variant]["host_in_out"]["p50_ms"] for variant in results},
                      "host_work_and_copies_ms": results["default"]["host_in_out"]["p50_ms"]
                      - results["default"]["device_resident"]["p50_ms"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
