"""ACT ``predict_chunk`` latency at batch 1, and where it goes: an A/B of the cuDNN attention path, and the same
jitted chunk with the observation already on the device (no host -> device copy, no device -> host copy).

    python benchmarks/predict_latency.py            # default ACT (bf16 compute), two 480x640 cameras, on the GPU
    python benchmarks/predict_latency.py --tiny     # CPU smoke check

Variants: ``default`` (the library's choice; at batch 1 the XLA path, ``act.CUDNN_ATTENTION_MIN_BATCH``),
``cudnn`` (cuDNN attention wherever its probe accepts the shape) and ``xla`` (never cuDNN). Prints one JSON line
per variant, then a summary line. Each variant is a fresh ``Policy`` (a fresh jit), so the switch retraces. ``cudnn_decisions`` lists what the model's trace asked and the
probe answered, per (q shape, k shape, masked): so a timing says which path ran.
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

    image_size = (48, 64) if args.tiny else (480, 640)
    config, norm_stats = benchmark_config(image_size, args.tiny)
    config = dataclasses.replace(config, compute_dtype=args.dtype)
    variables = act.init(jax.random.key(0), config)
    obs = {k: v for k, v in make_batch(np.random.default_rng(1), config, 1, image_size).items()
           if k.startswith("observation.")}

    decisions: dict[str, bool] = {}
    use_cudnn = act._use_cudnn_attention

    def recording(q, k, key_mask):
        answer = use_cudnn(q, k, key_mask)
        decisions[f"q{list(q.shape)} k{list(k.shape)} masked={key_mask is not None}"] = bool(answer)
        return answer

    device = jax.local_devices()[0]
    results = {}
    default_min_batch = act.CUDNN_ATTENTION_MIN_BATCH
    for variant in ("default", "cudnn", "xla"):
        act.CUDNN_ATTENTION_MIN_BATCH = 1 if variant == "cudnn" else default_min_batch
        act._use_cudnn_attention = (lambda q, k, key_mask: False) if variant == "xla" else recording
        decisions.clear()
        policy = registry.build_policy("act", config, variables, norm_stats)
        results[variant] = predict_latencies(policy, obs, args.calls)
        line = {"benchmark": "predict_latency", "variant": variant, "dtype": args.dtype, **results[variant],
                "cudnn_decisions": dict(decisions) if variant != "xla" else "forced off",
                "device": device.device_kind, "jax": jax.__version__, "tiny": args.tiny}
        print(json.dumps(line), flush=True)
    act._use_cudnn_attention, act.CUDNN_ATTENTION_MIN_BATCH = use_cudnn, default_min_batch
    print(json.dumps({"benchmark": "predict_latency_summary", "device": device.device_kind,
                      **{f"{variant}_p50_ms": results[variant]["host_in_out"]["p50_ms"] for variant in results},
                      "host_work_and_copies_ms": results["default"]["host_in_out"]["p50_ms"]
                      - results["default"]["device_resident"]["p50_ms"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
