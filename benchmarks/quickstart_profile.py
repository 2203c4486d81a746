"""The main job's phases split into JAX tracing, lowering, XLA compiling and the rest (running, I/O), one JSON line.

    python benchmarks/quickstart_profile.py [--out /tmp/quickstart_profile] [--episodes 10] [--steps 500]

Runs ``examples/quickstart.py``'s ``run_quickstart`` with its defaults (or the sizes given) and listens to JAX's
compile-time events (``jax.monitoring``: jaxpr trace, jaxpr -> MLIR, backend compile). Each event is charged to
the phase (collect / train / eval_expert / eval_act) whose wall-clock window it ended in; ``run_s`` is the
phase's wall time minus the three. Prints ``{"phases": {phase: {"wall_s", "trace_s", "lower_s", "compile_s",
"run_s", "compiles"}}, "total_s", "cpu", "versions", ...}``. ``--env-trace-cache off`` builds rollouts with the
env's batched reset/step traced inside each rollout (no ``jaxact.sim.evaluate.batched_env`` reuse): the A/B of
that cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
          "/jax/core/compile/backend_compile_duration": "compile_s"}
PHASE_MESSAGES = (("1/4", "collect"), ("2/4", "train"), ("3/4", "eval_expert"), ("4/4", "eval_act"))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: a new temporary folder)")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--env-trace-cache", choices=("on", "off"), default="on")
    args = parser.parse_args(argv)

    import jax
    import quickstart

    if args.env_trace_cache == "off":
        import jaxact.sim.evaluate as evaluate_module
        from jaxact.sim.env import PickPlaceEnv

        def traced_per_rollout(config):
            env = PickPlaceEnv(config)
            return jax.vmap(env.reset), jax.vmap(env.step)

        evaluate_module.batched_env = traced_per_rollout

    events: list[tuple[float, str, float]] = []  # (end time, kind, seconds)

    def listener(event: str, duration_s: float, **_):
        if event in EVENTS:
            events.append((time.perf_counter(), EVENTS[event], float(duration_s)))

    jax.monitoring.register_event_duration_secs_listener(listener)
    windows: list[tuple[str, float]] = []  # (phase, start time)
    original_print = print

    def progress_print(*values, **kwargs):
        text = " ".join(str(v) for v in values)
        for marker, phase in PHASE_MESSAGES:
            if text.startswith(f"[quickstart] {marker}"):
                windows.append((phase, time.perf_counter()))
        original_print(*values, **kwargs)

    quickstart.print = progress_print  # the quickstart announces each phase; listen without changing it
    overrides = {k: v for k, v in (("episodes", args.episodes), ("steps", args.steps)) if v is not None}
    config = dataclasses.replace(quickstart.QuickstartConfig(), **overrides)
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="jaxact_quickstart_profile_"))
    start = time.perf_counter()
    report = quickstart.run_quickstart(config, out_dir, progress=True)
    end = time.perf_counter()

    bounds = [t for _, t in windows[1:]] + [end]
    phases = {}
    for (phase, t0), t1 in zip(windows, bounds):
        row = {"wall_s": round(report["times_s"].get(phase, t1 - t0), 2), "trace_s": 0.0, "lower_s": 0.0,
               "compile_s": 0.0, "compiles": 0}
        for t, kind, seconds in events:
            if t0 <= t < t1:
                row[kind] += seconds
                row["compiles"] += kind == "compile_s"
        for kind in ("trace_s", "lower_s", "compile_s"):
            row[kind] = round(row[kind], 2)
        row["run_s"] = round(row["wall_s"] - row["trace_s"] - row["lower_s"] - row["compile_s"], 2)
        phases[phase] = row
    versions = {}
    for name in ("jax", "jaxlib", "flax", "mujoco", "mujoco-mjx"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    print(json.dumps({
        "benchmark": "quickstart_profile", "env_trace_cache": args.env_trace_cache, "phases": phases,
        "total_s": round(end - start, 1), "config": dataclasses.asdict(config), "cpu": cpu_model(),
        "cpu_count": len(__import__("os").sched_getaffinity(0)), "python": platform.python_version(),
        "versions": versions, "rates": {k: {s: v[s]["successes"] for s in ("pick", "place", "full")}
                                        for k, v in report["rates"].items()},
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
