#!/usr/bin/env bash
# On a GPU machine: install the carried wheels, check the environment, run the benchmarks.
# Usage (device tool, carry [".whl", ".gl"]):  bash benchmarks/run_gpu.sh ENTRY...   (entries: the case labels below)
#   the train ratio and predict check (H100):  train-bf16 predict train-bf16   (two same-run ratios, ~6 min cold);
#   an A/B in the rest of a 560 s call:  profile-ab3  (AB_PARTS: act_profile parts, default "new separate_stem_pool");
#   the study in one call (STUDY_ARGS: more flags):  study
#   traces and sweeps:  profile-new profile-ab2 attn-blocks sim-profile (docs/benchmarks.md: the current figures)
# Each benchmark prints one JSON line; all of them are appended to $OUT/results.jsonl, logs to $OUT/*.log.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
# A persistent compilation cache on the machine (not under $OUT): a program compiled by one benchmark (the train
# step takes 64-86 s) is reused by the next one in this call or in a later call while the machine stays warm.
# A cache hit shows as a short compile_s: quote compile times only from a first compile.
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_compilation_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
site=/tmp/site
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target $site .whl/*.whl || exit 1
[ -f .whl/av-18.1.1.tar.xz ] && tar -xJf .whl/av-18.1.1.tar.xz -C $site
# The peer for --lerobot: LeRobot 0.6.1 and those of its imports the image lacks (torch, torchvision, OpenCV and
# huggingface_hub are there), as wheels in .lrw (carry it with .whl).
[ -d .lrw ] && { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target $site .lrw/*.whl || exit 1; }
export PYTHONPATH=$PWD:$site
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
export MUJOCO_GL=egl
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; nproc; python3 --version
  python3 -c 'import jax, flax, optax, orbax.checkpoint, mujoco, av, torch; print("jax", jax.__version__, jax.devices(), "flax", flax.__version__, "mujoco", mujoco.__version__, "av", av.__version__, "torch", torch.__version__)'
} 2>&1 | tee "$OUT/env.log"
run() {  # name, command...
  local name=$1; shift
  echo "== $name: $*" | tee -a "$OUT/commands.log"
  local t0=$SECONDS
  "$@" > "$OUT/$name.log" 2>&1; local rc=$?
  grep -h '^{' "$OUT/$name.log" >> "$OUT/results.jsonl"
  echo "   rc=$rc in $((SECONDS - t0)) s" | tee -a "$OUT/commands.log"; tail -3 "$OUT/$name.log"
}
for what in "$@"; do case $what in
  train)  run train_step timeout 330 python3 benchmarks/train_step.py --lerobot ;;
  train-bf16) run train_step timeout 260 python3 benchmarks/train_step.py --lerobot --dtypes bfloat16 ;;
  render) run render timeout 120 python3 benchmarks/render.py --worlds 1 64 512 4096 --height 96 --width 128 ;;
  sim)    run sim timeout 220 python3 benchmarks/sim.py --worlds 1 512 4096 --act-episodes 1000 --act-batch 500 ;;
  loader) run loader timeout 170 python3 benchmarks/loader.py --gpu-host ;;
  loader-native) run loader timeout 105 python3 benchmarks/loader.py --episodes 12 --frames-per-episode 337 --repeats 1 --batches 500 --skip-resized --no-stats ;;
  sim-main) run sim timeout 270 python3 benchmarks/sim.py --worlds 1 4096 ;;
  sim-4096) run sim timeout 200 python3 benchmarks/sim.py --worlds 4096 ;;
  sim-render) run sim timeout 150 python3 benchmarks/sim.py --worlds 4096 --render-only ;;  # ~110 s: the headline only
  sim-sweep) run sim timeout 250 python3 benchmarks/sim.py --worlds 4096 8192 --render-only ;;  # is 4096 worlds launch-bound?
  sim-ls4) run sim_ls4 timeout 150 python3 benchmarks/sim.py --worlds 4096 --render-only --solver-ls-iterations 4 ;;  # same-run A/B with sim-sweep's 4,096
  sim-retry)  # if sim hit openxla/xla#49299 (dynamic-slice offset behind a nested while), rerun without that pass
    if grep -q 'Failed to evaluate instruction' "$OUT/sim.log" 2>/dev/null; then
      XLA_FLAGS="${XLA_FLAGS:-} --xla_disable_hlo_passes=dynamic-slice-annotator" \
        run sim_no_annotator timeout 200 python3 benchmarks/sim.py --worlds 4096
    fi ;;
  sim-ab) run sim timeout 150 python3 benchmarks/sim.py --worlds 4096 --render-only
          run sim_ls20 timeout 150 python3 benchmarks/sim.py --worlds 4096 --render-only --solver-ls-iterations 20 ;;
  sim-profile) run sim_profile timeout 200 python3 benchmarks/sim_profile.py --worlds 4096 --dump-dir "$OUT/sim_profile" ;;
  sim-act) run sim_act timeout 240 python3 benchmarks/sim.py --act-only --act-episodes 1000 --act-batch 500 ;;
  profile) run act_profile timeout 400 python3 benchmarks/act_profile.py --parts new direct_stem xla_attention --steps 30 \
             --budget-s 260 --child-timeout-s 125 --dump-dir "$OUT/profile" ;;
  profile-new) run act_profile timeout 200 python3 benchmarks/act_profile.py --parts new --steps 30 \
             --budget-s 180 --child-timeout-s 170 --dump-dir "$OUT/profile" ;;
  profile-ab2) run act_profile_ab2 timeout 420 python3 benchmarks/act_profile.py --parts flat_params parts pad_maxpool optax_norm \
             --steps 30 --budget-s 250 --child-timeout-s 190 --dump-dir "$OUT/profile_ab2" ;;
  profile-ab3)  # act_profile parts ($AB_PARTS) in whatever is left of a 560 s call (~105 s a part: compile 64-86 s)
    left=$((560 - SECONDS))
    if [ $left -gt 170 ]; then run act_profile_ab3 timeout $left python3 benchmarks/act_profile.py \
             --parts ${AB_PARTS:-new separate_stem_pool} \
             --steps 30 --budget-s $((left - 165)) --child-timeout-s 155 --dump-dir "$OUT/profile_ab3"; fi ;;
  predict) run predict_latency timeout 150 python3 benchmarks/predict_latency.py ;;  # cuDNN on/off, host copies vs device-resident
  attn)   run attention timeout 120 python3 benchmarks/attention.py ;;  # fused vs unfused training attention, ~1 min
  attn-blocks) run attention_blocks timeout 120 python3 benchmarks/attention.py --shapes encoder_self --blocks 64x64 128x64 64x128 128x128 32x64 64x64x8x2 64x64x4x3 128x64x8x3 ;;  # the fused kernels' launches, ~60 s
  train-unfused) run train_step_unfused timeout 170 python3 benchmarks/train_step.py --dtypes bfloat16 --unfused-attention --no-predict ;;
  train-stems) run train_step timeout 260 python3 benchmarks/train_step.py --lerobot --dtypes bfloat16
               run train_step_direct_stem timeout 100 python3 benchmarks/train_step.py --dtypes bfloat16 --stem direct --no-predict ;;
  study)  # the study in one call: collect, train ACT for what the budget allows, evaluate, report + bundle
    # (STUDY_LEAVE_S: seconds the training leaves for the evaluation, default 200; STUDY_ARGS: more flags)
    left=$((570 - SECONDS))
    run study timeout $left python3 examples/reproduce_study.py collect train-act eval-act report --policies act \
        --out /tmp/study --time-budget-s $((left - 20)) --leave-after-training-s ${STUDY_LEAVE_S:-200} \
        --allow-partial ${STUDY_ARGS:-} --bundle "$OUT/study_bundle.tar.gz"
    cp /tmp/study/results.json /tmp/study/results.md "$OUT/" 2>/dev/null ;;
  tests)  run tests timeout 300 python3 -m pytest -q -x -p no:cacheprovider tests/models tests/sim/test_render.py ;;
esac; done
ls -la "$OUT"
