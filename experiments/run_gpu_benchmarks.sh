#!/usr/bin/env bash
# The open GPU runs of PERF.md, in the order of what they settle, each under its own time limit
# and with its whole log kept (stdout and stderr) in $OUT (default perf_logs/). From the root:
#   OUT=perf_logs bash experiments/run_gpu_benchmarks.sh [first-run-number [last-run-number]]
#   OUT=perf_logs bash experiments/run_gpu_benchmarks.sh 3,1     (a comma list: those runs, in that order)
#   OUT=perf_logs bash experiments/run_gpu_benchmarks.sh 3 3     (one run alone: a lone number runs
#                                                             from there to the last run)
# Runs 1 and 3 (the two profiles the unmet targets need) fit one 10-minute device call, as do
# runs 1-2; pass run numbers to go on from there in a later call. Run 10 is run 1 without the
# cuDNN-attention rows, and run 11 is run 3 at batch 4096 only, each for a call with under 5
# minutes of device time left. Runs 12 and 13 are the two profiles alone (one program each: the
# step's traced kernels, what Done-when asks for) for a call with about 5 minutes: `12,13`.
# Device time: a failed start costs about 90 s on nvidia-h100-x1 and 180 s on nvidia-h200, and
# with under about 450 s left an nvidia-h200 call is refused and still costs 180 s, so make the
# last try an nvidia-h100-x1 one; under about 300 s (refused at 284 s) that one too is refused
# and costs 90 s, so make none (PERF.md, device record).
# The device image lacks MuJoCo, MJX, tfds and grain: install the wheels of ../shared/device/
# wheels.sh first (its printed prelude). Run 9 (MuJoCo Warp against MJX-JAX) also needs warp-lang,
# which travels in two parts: experiments/warp_kit.sh. Run 14 (the loader's worker processes on
# the device host's cores) reads the 224 px dataset of bench_input's docstring from runs/data224
# (ignored; carry it, 12 MB). Runs 15 and 16 time what the deviceless compile of experiments/
# gpu_cost.py predicts (lean backward, cuDNN attention, blocks not scanned); with run 13 they fit
# one call: `13,15,16`. Run 3 now times batches 4096-16384 (measured 2026-12-21 on an H100 up to
# 8192 in its 300 s: PERF.md). Runs 2 and 16 ran out of time under 200 s on a fresh H100 (its
# first unscanned ViT-L compile took about 4 minutes); their limits are now 330 and 420 s. Run 17
# (batch 192) fits an H200; on an H100 its 54 GiB temp buffer failed to allocate on demand
# (PERF.md), so it now preallocates 95% of the card, which may let it fit there too. Run 18 times the
# decoders' matmul convolutions against cuDNN's in the unscanned step, and run 19 the closed loop
# with cuDNN's (lax) convolutions, beside run 2's matmul ones. Run 20 traces the unscanned step
# with command buffers off, so that every kernel of the trace joins its roofline (bench_train's
# profile prints the join: experiments/trace_roofline.py), and times the step without them.
# Run 21 times the position-embedding gradient as a matmul (model.pos_grad_matmul) against
# the reduce that lays the residual stream out batch-minor (PERF.md, training); run 22 is its
# first row alone (one compile), for a call with under 10 minutes of device time left. Run 23
# times the text cross-attention as cuDNN's fused kernel (model.cross_attention_impl) against
# XLA's einsums. Run 24 measures the card's ceilings and the exact GELU's kernels in each form
# (erfc against erf: bound by arithmetic, not memory; PERF.md, training, 2026-12-23), and a
# residual add with its LayerNorm as XLA fuses them and as one Pallas op; with run 22 (the step
# as now) it fits one call: `24,22`. Run 25 traces the step with every gemm
# left to cuBLAS (XLA's Triton gemms off): on the card each MLP block's forward had a second
# MLP-wide kernel that the deviceless compile (no autotuning, no Triton) does not have. Run 26
# times the residual adds kept out of the gemms in training (model.residual_barrier, as now)
# against their folding into the gemms with a copy of the stream each (as before 2026-12-23
# evening); its first row alone is run 22 (one compile), for a call with little time left.
# Run 27 times and traces the step with each residual add and its LayerNorm as one Pallas
# (Triton) op (model.add_norm_impl=pallas; run 22 is the same step without); run 28 times it
# at batch 256 (run 17's second row is the same step without). Run 29 times the Pallas add-norm's
# kernels alone over launch shapes (fused_norm.Kernels), to pick the fastest. Run 30 times batch-1
# goal prediction with the Pallas add-norm against XLA's form. Run 31 times the step with Adam over
# one flat vector (train.flat_optimizer) against the tree. Run 32 times ViT-L's self-attention
# alone in each model.attention_impl, the Pallas kernels at several tile sizes (a minute), and
# run 33 the step with the Pallas attention against cuDNN's (measured on an H100 2026-12-24).
# Runs 34 and 35 time batch-1 goal prediction with XLA's attention against cuDNN's, unscanned
# and scanned (on an H200 unscanned cuDNN took 5.77 ms against scanned XLA's 4.41). Run 36 times
# the unscanned batch-256 step with the text cross-attention's core as fsjax's Pallas kernels
# (model.cross_attention_impl=pallas) against the einsums; on a fresh machine each of its two
# compiles can take 4-5 minutes, so give it a call of its own. Run 37 times that core alone in each
# form and at several launch shapes (under a minute). Runs 38 and 39 time that core as Pallas
# kernels in batch-1 goal prediction (scanned) and in the closed loop (ViT-S at 112, batch 4096).
# Run 40 times the batch-256 step with the scanned layout's stacked params and the blocks unrolled
# (model.unroll_scan: the optimizer over 67 leaves, not 619) with run 36's fastest settings, one
# compile: run it on the machine that ran 36, whose Pallas row it is held against. Run 41 times
# both layouts at batch 96 in one process, and run 42 batch-1 goal prediction scanned against
# unrolled over the stacked params (the scanned call's 71 arrays, the unscanned program). Run 43
# is run 36's Pallas row alone (one compile), the unscanned step that run 40 is held against
# when the two go in separate calls on one warm machine. Run 44 is run 40 with command buffers
# off and traced, so that every kernel joins its roofline: with run 40 (`40,44`), the stacked
# gradients as one concatenation (jax.lax.unstack) against the 2026-12-25 evening trace of their
# 24 pads summed (PERF.md). Runs 45 and 46 are the issue's closed-loop sweep with today's code
# and fastest settings: ViT-S at 112 and at 224, batches 64, 256 and 1024, each profiled by stage
# with its physics-only rate (the sweep's rows so far are from 2026-12-15 to 12-23 code, and 224
# at batch 1024 was never run); a call each.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-perf_logs}
mkdir -p "$out"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/fsjax-jax-cache}
# Every profile's trace comes back in one archive (the device tool returns at most 8 files).
export FSJAX_KEEP_TRACES=${FSJAX_KEEP_TRACES:-/tmp/fsjax-traces}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/card.txt" 2>&1
date -u >> "$out/card.txt"
runs=(
  "300 train_profile python3 -m experiments.bench_train --batches=64 --dtypes=bfloat16 --attention=xla,cudnn --conv_impls=lax,matmul --scan_blocks --notorch --profile_batches=64"
  "330 rollout_bf16 python3 experiments/bench_rollout.py --image_sizes=112 --batches=4096 --profile_batches=4096 --trace_batches=4096 --dtype=bfloat16 --conv_impl=matmul"
  "300 physics_solvers python3 experiments/bench_physics.py --batches=4096,8192,16384 --solvers=6:6,6:4 --trace_batches=4096"
  "360 train_remat python3 -m experiments.bench_train --batches=96,192 --dtypes=bfloat16 --scan_blocks --remat --remat_policies=dots,nothing --notorch"
  "200 sim_caps python3 experiments/bench_sim.py --batches=1024,4096 --steps=100"
  "200 sim_nocaps python3 experiments/bench_sim.py --batches=1024,4096 --steps=100 --max_geom_pairs=-1 --max_contact_points=-1"
  "300 rollout_224 python3 experiments/bench_rollout.py --image_sizes=224 --batches=64,256 --profile_batches=256"
  "300 infer python3 -m experiments.bench_infer --config=forcesight --dtypes=float32,bfloat16 --scan_blocks"
  "420 physics_warp python3 experiments/bench_physics.py --impls=jax,warp --batches=4096,8192 --solvers=6:6,6:2 --trace_batches=4096"
  "220 train_profile_short python3 -m experiments.bench_train --batches=64 --dtypes=bfloat16 --attention=xla --conv_impls=lax,matmul --scan_blocks --notorch --profile_batches=64 --steps=6 --warmup=2"
  "200 physics_profile_short python3 experiments/bench_physics.py --batches=4096 --solvers=6:6,6:2 --trace_batches=4096"
  "150 train_profile_min python3 -m experiments.bench_train --batches=64 --dtypes=bfloat16 --attention=xla --conv_impls=lax --scan_blocks --notorch --profile_batches=64 --steps=4 --warmup=1"
  "130 physics_profile_min python3 experiments/bench_physics.py --batches=4096 --solvers=6:6 --trace_batches=4096 --repeats=2"
  "200 input_workers python3 -m experiments.bench_input --data_dir=runs/data224/forcesight_sim/1.0.0 --batch_size=96 --worker_processes=0,4,8 --threads=1,4,8 --device_prefetch=2 --batches=10"
  "220 train_lean python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=xla,cudnn --lean_backward=true,false --scan_blocks --notorch --steps=5 --warmup=1"
  "420 train_unscanned python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --notorch --steps=5 --warmup=1 --profile_batches=96"
  "400 train_unscanned_192 env XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=192,256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --notorch --steps=5 --warmup=1"
  "480 train_unscanned_convs python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=lax,matmul --notorch --steps=5 --warmup=1"
  "330 rollout_convs python3 experiments/bench_rollout.py --image_sizes=112 --batches=4096 --profile_batches=4096 --dtype=bfloat16 --conv_impl=lax"
  "420 train_trace_unbuffered env XLA_FLAGS=--xla_gpu_enable_command_buffer= python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --notorch --steps=5 --warmup=1 --profile_batches=96"
  "560 train_pos_grad python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --pos_grad_matmul=true,false --notorch --steps=5 --warmup=1"
  "330 train_now python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --notorch --steps=5 --warmup=1"
  "560 train_cross_cudnn python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --cross_attention=cudnn,xla --notorch --steps=5 --warmup=1"
  "150 roofline_gelu python3 -m experiments.bench_roofline"
  "420 train_cublas_only env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --notorch --steps=5 --warmup=1 --profile_batches=96"
  "560 train_residual python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --residual_barrier=true,false --notorch --steps=5 --warmup=1"
  "560 train_add_norm python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --notorch --steps=5 --warmup=1 --profile_batches=96"
  "420 train_add_norm_256 env XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --notorch --steps=5 --warmup=1"
  "300 add_norm_sweep python3 -m experiments.bench_roofline --add_norm_sweep"
  "300 infer_add_norm python3 -m experiments.bench_infer --dtypes=bfloat16 --attention=cudnn --add_norm_impl=xla,pallas --calls=300 --torch=false"
  "560 train_flat_adam python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --flat_optimizer=false,true --notorch --steps=5 --warmup=1"
  "120 roofline_attention python3 -m experiments.bench_roofline --tables=attention"
  "560 train_attention_pallas python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=pallas,cudnn --conv_impls=matmul --add_norm_impl=pallas --notorch --steps=5 --warmup=1"
  "330 infer_attention python3 -m experiments.bench_infer --dtypes=bfloat16 --attention=xla,cudnn --calls=300 --torch=false"
  "200 infer_attention_scanned python3 -m experiments.bench_infer --dtypes=bfloat16 --attention=xla,cudnn --calls=300 --torch=false --scan_blocks"
  "590 train_cross_pallas_256 env XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --cross_attention=pallas,xla --notorch --steps=5 --warmup=1"
  "150 roofline_cross_attention python3 -m experiments.bench_roofline --tables=cross_attention"
  "200 infer_cross_pallas python3 -m experiments.bench_infer --dtypes=bfloat16 --attention=xla --cross_attention=xla,pallas --calls=300 --torch=false --scan_blocks"
  "330 rollout_cross_pallas python3 experiments/bench_rollout.py --image_sizes=112 --batches=4096 --profile_batches=4096 --dtype=bfloat16 --conv_impl=matmul --cross_attention_impl=pallas"
  "450 train_unrolled_256 env XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --cross_attention=pallas --unroll_scan=true --notorch --steps=5 --warmup=1"
  "560 train_unrolled python3 -m experiments.bench_train --batches=96 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --cross_attention=pallas --unroll_scan=true,false --notorch --steps=5 --warmup=1"
  "330 infer_unrolled python3 -m experiments.bench_infer --dtypes=bfloat16 --attention=xla --unroll_scan=false,true --calls=300 --torch=false --scan_blocks"
  "450 train_cross_pallas_256_only env XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --cross_attention=pallas --notorch --steps=5 --warmup=1"
  "500 train_unrolled_256_trace env XLA_FLAGS=--xla_gpu_enable_command_buffer= XLA_PYTHON_CLIENT_PREALLOCATE=true XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 -m experiments.bench_train --batches=256 --dtypes=bfloat16 --attention=cudnn --conv_impls=matmul --add_norm_impl=pallas --cross_attention=pallas --unroll_scan=true --notorch --steps=5 --warmup=1 --profile_batches=256"
  "580 rollout_sweep_112 python3 experiments/bench_rollout.py --image_sizes=112 --batches=64,256,1024 --profile_batches=64,256,1024 --dtype=bfloat16 --conv_impl=matmul --cross_attention_impl=pallas"
  "580 rollout_sweep_224 python3 experiments/bench_rollout.py --image_sizes=224 --batches=64,256,1024 --profile_batches=64,256,1024 --dtype=bfloat16 --conv_impl=matmul --cross_attention_impl=pallas"
)
if [[ "${1:-}" == *,* ]]; then
  IFS=, read -r -a order <<< "$1"
else
  first=${1:-1} last=${2:-${#runs[@]}}
  if ! [[ "$first" =~ ^[0-9]+$ && "$last" =~ ^[0-9]+$ ]] || [ "$first" -gt "$last" ]; then
    echo "no runs $first-$last (runs are 1-${#runs[@]})" >&2
    exit 2
  fi
  order=()
  for ((n = first; n <= last; n++)); do order+=("$n"); done
fi
for n in "${order[@]}"; do  # every number checked before anything runs
  if ! [[ "$n" =~ ^[0-9]+$ ]] || [ "$n" -lt 1 ] || [ "$n" -gt "${#runs[@]}" ]; then
    echo "no run $n (runs are 1-${#runs[@]})" >&2
    exit 2
  fi
done
# After every run, not once at the end: a call's own time limit may cut a later run off, and the
# traces of the runs before it still come back.
keep_traces() {
  compgen -G "$FSJAX_KEEP_TRACES/trace-*.json.gz" > /dev/null || return 0
  tar -cf "$out/traces.tar" -C "$FSJAX_KEEP_TRACES" . || return 0
  if [ "$(stat -c %s "$out/traces.tar")" -gt 16000000 ]; then  # over what the device tool returns
    echo "   traces.tar is over 16 MB: left out" && rm "$out/traces.tar"
  fi
}
for n in "${order[@]}"; do
  i=$((n - 1))
  read -r limit name cmd <<< "${runs[$i]}"
  echo "== run $n ($name), limit ${limit} s: $cmd"
  start=$(date +%s)
  timeout "$limit" $cmd > "$out/$n-$name.log" 2>&1
  rc=$?
  echo "   exit $rc after $(( $(date +%s) - start )) s; table:"
  grep -E '^\||^timed before|FAILED|failed|Error' "$out/$n-$name.log" | tail -30
  keep_traces
done
