"""The per-kernel roofline of XLA:GPU program text, on hand-written HLO (no GPU plugin needed)."""
import importlib.metadata
import os
import sys

import pytest

from experiments import gpu_cost, hlo_roofline

# A scan of three steps: each reads a slice of a stacked buffer, writes one into it in place, and
# runs a cuBLAS matmul; the entry zero-initialises the stack first.
_SCAN_MODULE = """HloModule jit_step, is_scheduled=true

%fused_broadcast () -> f32[4,8,16] {
  %constant.0 = f32[] constant(0)
  ROOT %broadcast.0 = f32[4,8,16]{2,1,0} broadcast(%constant.0), dimensions={}
}

%fused_compare (param_0.1: s32[]) -> pred[] {
  %param_0.1 = s32[] parameter(0)
  %constant.1 = s32[] constant(3)
  ROOT %compare.0 = pred[] compare(%param_0.1, %constant.1), direction=LT
}

%fused_increment (param_0.2: s32[]) -> s32[] {
  %param_0.2 = s32[] parameter(0)
  %constant.2 = s32[] constant(1)
  ROOT %add.0 = s32[] add(%param_0.2, %constant.2)
}

%fused_read (param_0.3: f32[4,8,16], param_1.3: s32[]) -> f32[8,16] {
  %param_0.3 = f32[4,8,16]{2,1,0} parameter(0)
  %param_1.3 = s32[] parameter(1)
  %constant.3 = s32[] constant(0)
  %dynamic-slice.0 = f32[1,8,16]{2,1,0} dynamic-slice(%param_0.3, %param_1.3, %constant.3, \
      %constant.3), dynamic_slice_sizes={1,8,16}
  ROOT %bitcast.3 = f32[8,16]{1,0} bitcast(%dynamic-slice.0)
}

%fused_update (param_0.4: f32[4,8,16], param_1.4: f32[8,16], param_2.4: s32[]) -> f32[4,8,16] {
  %param_0.4 = f32[4,8,16]{2,1,0} parameter(0)
  %param_1.4 = f32[8,16]{1,0} parameter(1)
  %bitcast.4 = f32[1,8,16]{2,1,0} bitcast(%param_1.4)
  %param_2.4 = s32[] parameter(2)
  %constant.4 = s32[] constant(0)
  ROOT %dynamic-update-slice.0 = f32[4,8,16]{2,1,0} dynamic-update-slice(%param_0.4, %bitcast.4, \
      %param_2.4, %constant.4, %constant.4)
}

%condition (state.1: (s32[], f32[4,8,16], f32[8,16], f32[16,16])) -> pred[] {
  %state.1 = (s32[], f32[4,8,16]{2,1,0}, f32[8,16]{1,0}, f32[16,16]{1,0}) parameter(0)
  %i.1 = s32[] get-tuple-element(%state.1), index=0
  ROOT %compare_fusion = pred[] fusion(%i.1), kind=kLoop, calls=%fused_compare
}

%body (state.2: (s32[], f32[4,8,16], f32[8,16], f32[16,16])) -> (s32[], f32[4,8,16], f32[8,16], \
      f32[16,16]) {
  %state.2 = (s32[], f32[4,8,16]{2,1,0}, f32[8,16]{1,0}, f32[16,16]{1,0}) parameter(0)
  %i.2 = s32[] get-tuple-element(%state.2), index=0
  %stack.2 = f32[4,8,16]{2,1,0} get-tuple-element(%state.2), index=1
  %x.2 = f32[8,16]{1,0} get-tuple-element(%state.2), index=2
  %w.2 = f32[16,16]{1,0} get-tuple-element(%state.2), index=3
  %read_fusion = f32[8,16]{1,0} fusion(%stack.2, %i.2), kind=kLoop, calls=%fused_read, \
      metadata={op_name="jit(step)/jvp(Net)/while/body/dynamic_slice"}
  %matmul = (f32[8,16]{1,0}, s8[4194304]{0}) custom-call(%read_fusion, %w.2), \
      custom_call_target="__cublas$lt$matmul", \
      metadata={op_name="jit(step)/jvp(Net)/while/body/Dense_0/dot_general"}, \
      backend_config={"gemm_backend_config": {"dot_dimension_numbers": \
      {"lhs_contracting_dimensions": ["1"], "rhs_contracting_dimensions": ["0"], \
      "lhs_batch_dimensions": [], "rhs_batch_dimensions": []}}}
  %y.2 = f32[8,16]{1,0} get-tuple-element(%matmul), index=0
  %update_fusion = f32[4,8,16]{2,1,0} fusion(%stack.2, %y.2, %i.2), kind=kLoop, \
      calls=%fused_update, metadata={op_name="jit(step)/jvp(Net)/while/body/dynamic_update_slice"}
  %increment_fusion = s32[] fusion(%i.2), kind=kLoop, calls=%fused_increment
  ROOT %tuple.2 = (s32[], f32[4,8,16]{2,1,0}, f32[8,16]{1,0}, \
      f32[16,16]{1,0}) tuple(%increment_fusion, %update_fusion, %y.2, %w.2)
}

ENTRY %main (w: f32[16,16], x: f32[8,16]) -> f32[4,8,16] {
  %w = f32[16,16]{1,0} parameter(0)
  %x = f32[8,16]{1,0} parameter(1)
  %zeros_fusion = f32[4,8,16]{2,1,0} fusion(), kind=kLoop, calls=%fused_broadcast
  %zero = s32[] constant(0)
  %init = (s32[], f32[4,8,16]{2,1,0}, f32[8,16]{1,0}, f32[16,16]{1,0}) tuple(%zero, \
      %zeros_fusion, %x, %w)
  %loop = (s32[], f32[4,8,16]{2,1,0}, f32[8,16]{1,0}, f32[16,16]{1,0}) while(%init), \
      condition=%condition, body=%body, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %out = f32[4,8,16]{2,1,0} get-tuple-element(%loop), index=1
}
"""

# cuDNN flash attention over (B, T, H, D) = (2, 8, 4, 16), forward and backward.
_ATTENTION_MODULE = """HloModule jit_attention, is_scheduled=true

ENTRY %main (q: bf16[2,8,4,16], k: bf16[2,8,4,16], v: bf16[2,8,4,16], \
      do: bf16[2,8,4,16]) -> bf16[2,4,8,16] {
  %q = bf16[2,8,4,16]{3,2,1,0} parameter(0)
  %k = bf16[2,8,4,16]{3,2,1,0} parameter(1)
  %v = bf16[2,8,4,16]{3,2,1,0} parameter(2)
  %do = bf16[2,8,4,16]{3,2,1,0} parameter(3)
  %fwd = (bf16[2,4,8,16]{3,1,2,0}, f32[2,4,8]{2,1,0}, u8[0]{0}) custom-call(%q, %k, %v), \
      custom_call_target="__cudnn$fmhaSoftmax", \
      metadata={op_name="jit(f)/jvp(Net)/MultiHeadDotProductAttention_0/attention_fwd"}
  %stats = f32[2,4,8]{2,1,0} get-tuple-element(%fwd), index=1
  %bwd = (bf16[2,4,8,16]{3,1,2,0}, bf16[2,4,8,16]{3,1,2,0}, bf16[2,4,8,16]{3,1,2,0}, \
      u8[0]{0}) custom-call(%q, %k, %v, %stats, %do), \
      custom_call_target="__cudnn$fmhaSoftmaxBackward", \
      metadata={op_name="jit(f)/transpose(jvp(Net))/MultiHeadDotProductAttention_0/attention_bwd"}
  ROOT %dq = bf16[2,4,8,16]{3,1,2,0} get-tuple-element(%bwd), index=0
}
"""


def _by_name(kernels):
  return {k.name: k for k in kernels}


def test_scan_kernels_launches_bytes_and_flops():
  kernels = hlo_roofline.kernels(_SCAN_MODULE)
  # Program order: the entry's broadcast, then the condition and the body of the loop.
  assert [k.name for k in kernels] == ["zeros_fusion", "compare_fusion", "read_fusion", "matmul",
                                       "update_fusion", "increment_fusion"]
  k = _by_name(kernels)
  assert [k[n].launches for n in k] == [1, 4, 3, 3, 3, 3]  # body x trips, condition x trips + 1
  assert k["zeros_fusion"].bytes == 4 * 8 * 16 * 4  # written only
  assert k["compare_fusion"].bytes == 4 + 1
  assert k["increment_fusion"].bytes == 4 + 4
  # The slice read from the stack, not the stack; the index; the slice written.
  assert k["read_fusion"].bytes == 8 * 16 * 4 + 4 + 8 * 16 * 4
  # In place: the update read and written, the index read, nothing of the stack.
  assert k["update_fusion"].bytes == 8 * 16 * 4 + 4 + 8 * 16 * 4
  # Both operands and the result; the s8 workspace counts nothing.
  assert k["matmul"].bytes == (8 * 16 + 16 * 16 + 8 * 16) * 4
  assert k["matmul"].flops == 2 * 8 * 16 * 16
  assert sum(x.flops for x in kernels if x.name != "matmul") == 0
  assert k["matmul"].kind == "gemm (__cublas$lt$matmul)"
  assert k["update_fusion"].kind == "kLoop fusion"
  assert {n: x.category for n, x in k.items()} == {
      "zeros_fusion": "zero-init of scan stacks and accumulators",
      "compare_fusion": "outside the model (augment, targets, loss, optimizer)",
      "read_fusion": "scan: slice read from a stack",
      "matmul": "gemm/conv",
      "update_fusion": "scan: slice written into a stack",
      "increment_fusion": "outside the model (augment, targets, loss, optimizer)"}


def test_summary_is_the_sum_of_per_kernel_rooflines():
  kernels = hlo_roofline.kernels(_SCAN_MODULE)
  # At 1 B/s and 1 FLOP/s a kernel takes max(bytes, flops) seconds: the matmul is compute-bound.
  s = hlo_roofline.summary(kernels, bandwidth=1.0, matmul_rate=1.0, launch_overhead=10.0)
  assert s["launches"] == 17 and s["matmul_launches"] == 3
  assert s["bytes"] == 2048 + 4 * 5 + 3 * (1028 + 2048 + 1028 + 8)
  assert s["flops"] == 3 * 4096
  assert s["matmul_seconds"] == 3 * 4096
  assert s["other_seconds"] == 2048 + 4 * 5 + 3 * (1028 + 1028 + 8)
  assert s["seconds"] == s["matmul_seconds"] + s["other_seconds"]
  assert s["with_overhead"] == s["seconds"] + 17 * 10.0
  rows = hlo_roofline.category_rows(kernels, 1.0, 1.0)
  assert rows[0][:2] == ["gemm/conv", 3] and sum(r[1] for r in rows) == 17
  top = hlo_roofline.top_rows(kernels, 1.0, 1.0, 2)
  assert len(top) == 2 and top[0][0] == "matmul" and top[0][7] == "compute"


def test_flash_attention_flops_from_the_operand_shapes():
  k = _by_name(hlo_roofline.kernels(_ATTENTION_MODULE))
  forward = 4 * 2 * 4 * 8 * 8 * 16  # 4 * B * H * Tq * Tk * D
  assert k["fwd"].flops == forward and k["bwd"].flops == 2.5 * forward
  assert k["fwd"].category == "attention: cuDNN flash attention"
  assert hlo_roofline.is_matmul(k["bwd"].kind)
  one = 2 * 8 * 4 * 16 * 2  # a bf16 (B, T, H, D) tensor
  assert k["fwd"].bytes == 3 * one + one + 2 * 4 * 8 * 4  # q, k, v; out and f32 stats
  assert k["bwd"].bytes == 4 * one + 2 * 4 * 8 * 4 + 3 * one  # q, k, v, dO, stats; dq, dk, dv


def test_a_loop_without_a_trip_count_is_refused():
  text = _SCAN_MODULE.replace(', backend_config={"known_trip_count":{"n":"3"}}', "")
  with pytest.raises(ValueError, match="known_trip_count"):
    hlo_roofline.kernels(text)


def test_missing_cuda_plugin_says_what_to_install(monkeypatch):
  monkeypatch.setitem(sys.modules, "jax_cuda12_plugin", None)  # import and find_spec then fail
  version = importlib.metadata.version("jax")
  with pytest.raises(SystemExit, match=f"pip install jax-cuda12-plugin=={version} "
                                       f"jax-cuda12-pjrt=={version}") as raised:
    gpu_cost.check_cuda_plugin()
  assert "jax_cuda12_plugin" in str(raised.value) and "no NVIDIA libraries" in str(raised.value)


def test_environment_adds_the_gpu_flags_once(monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=0")
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
  gpu_cost.configure_environment()
  gpu_cost.configure_environment()
  assert os.environ["XLA_FLAGS"].split() == ["--xla_gpu_autotune_level=0",
                                             "--xla_gpu_enable_triton_gemm=false"]
  assert os.environ["CUDA_VISIBLE_DEVICES"] == "-1"


# MJX's constraint solve on a batch of 2 envs with 3 dofs: a Cholesky of the Hessian and the two
# triangular solves of cho_solve (cuSOLVER and cuBLAS custom calls; the s8 is cuBLAS's workspace).
_SOLVE_MODULE = """HloModule jit_physics, is_scheduled=true

ENTRY %main (h: f32[2,3,3], g: f32[2,3,1]) -> f32[2,3,1] {
  %h = f32[2,3,3]{1,2,0} parameter(0)
  %g = f32[2,3,1]{1,2,0} parameter(1)
  %cholesky = (f32[2,3,3]{1,2,0}, s32[2]{0}) custom-call(%h), \
      custom_call_target="cusolver_potrf_ffi", \
      metadata={op_name="jit(physics)/vmap()/forward/solve/while/body/jit(_cholesky)/cholesky"}
  %l = f32[2,3,3]{1,2,0} get-tuple-element(%cholesky), index=0
  %solve = (f32[2,3,1]{1,2,0}, s8[65536]{0}) custom-call(%l, %g), \
      custom_call_target="__cublas$triangularSolve", \
      metadata={op_name="jit(physics)/vmap()/forward/solve/while/body/triangular_solve"}
  ROOT %x = f32[2,3,1]{1,2,0} get-tuple-element(%solve), index=0
}
"""


def test_a_loop_without_a_trip_count_runs_the_trips_given():
  text = _SCAN_MODULE.replace(', backend_config={"known_trip_count":{"n":"3"}}', "")
  k = _by_name(hlo_roofline.kernels(text, unknown_trips=5))
  launches = [k[name].launches for name in ("compare_fusion", "matmul", "zeros_fusion")]
  assert launches == [6, 5, 1]
  # A counted loop keeps its own count.
  assert _by_name(hlo_roofline.kernels(_SCAN_MODULE, unknown_trips=5))["matmul"].launches == 3


def test_batched_solves_flops_bytes_and_physics_stages():
  from experiments import gpu_cost_sim
  k = _by_name(hlo_roofline.kernels(_SOLVE_MODULE, categorize=gpu_cost_sim.physics_category))
  assert k["cholesky"].kind == "solve (cusolver_potrf_ffi)"
  assert k["solve"].kind == "solve (__cublas$triangularSolve)"
  assert not hlo_roofline.is_matmul(k["solve"].kind)
  assert k["cholesky"].flops == 2 * 3 ** 3 / 3  # B * n^3 / 3
  assert k["solve"].flops == 2 * 3 * 3 * 1      # B * n * n * m
  assert k["cholesky"].bytes == 2 * 9 * 4 + (2 * 9 * 4 + 2 * 4)  # in; factor and info out
  assert k["solve"].bytes == (2 * 9 + 2 * 3) * 4 + 2 * 3 * 4      # no workspace
  stage = "constraint solver: Newton iterations (Hessian, Cholesky, solve)"
  assert k["cholesky"].category == k["solve"].category == stage
  # The launch overhead is part of each category's time when asked for.
  rows = hlo_roofline.category_rows(list(k.values()), 1e30, 1e30, launch_overhead=1e-3)
  assert rows == [[stage, 2, "2.00", "0.00", "100.0%"]]


@pytest.mark.parametrize("op_name,stage", [
    ("jit(physics)/while/body/closed_call/vmap()/while/body/closed_call/forward/solve/while/body/"
     "while/body/reduce_sum", "constraint solver: line search"),
    ("jit(physics)/vmap()/forward/solve/dot_general", "constraint solver: setup"),
    ("jit(physics)/vmap()/forward/fwd_position/vmap(vmap())/mul",
     "fwd_position: kinematics, inertia, collision, constraint rows"),
    ("jit(physics)/vmap()/implicit/jit(_cholesky)/transpose", "integrator"),
    ("jit(physics)/vmap()/cond/branch_1_fun/vmap(jit(cross))/mul",
     "sensors (the last physics step's forward pass)"),
    ("jit(physics)/vmap()/select_n", "outside MuJoCo (the env's controls, health checks)"),
    ("", "copies and loop counters (XLA's, no op_name)"),
])
def test_physics_stages_from_mjx_op_names(op_name, stage):
  from experiments import gpu_cost_sim
  assert gpu_cost_sim.physics_category("kLoop fusion", "f", op_name, False) == stage


def test_the_h200_target_is_the_h100_chip_at_its_bandwidth():
  h100, h200 = gpu_cost.TARGETS["H100"], gpu_cost.TARGETS["H200"]
  assert (h100.bandwidth, h200.bandwidth) == (3.35e12, 4.8e12)
  assert h200.matmul_rate == h100.matmul_rate
  changed = [(a, b) for a, b in zip(h100.config.splitlines(), h200.config.splitlines()) if a != b]
  assert [a.split(":")[0].strip() for a, _ in changed] == [
      "memory_bandwidth", "device_memory_size", "device_description_str"]


_DEVICELESS_SCRIPT = """
from experiments import gpu_cost, hlo_roofline
gpu_cost.configure_environment()
import jax, jax.numpy as jp
from jax.sharding import NamedSharding, PartitionSpec
sharding = NamedSharding(gpu_cost.target_mesh(gpu_cost.TARGETS["H100"], "x"), PartitionSpec())
def f(x, w):
  return jax.lax.fori_loop(0, 3, lambda i, y: jp.tanh(y @ w), x)
args = gpu_cost.placed((jax.ShapeDtypeStruct((64, 32), jp.float32),
                        jax.ShapeDtypeStruct((32, 32), jp.float32)), sharding)
text = jax.jit(f, in_shardings=sharding, out_shardings=sharding).lower(*args).compile().as_text()
kernels = hlo_roofline.kernels(text)
gemms = [k for k in kernels if k.kind.startswith("gemm")]
print(len(kernels), len(gemms), gemms[0].launches, gemms[0].flops)
"""


_HAS_CUDA_PLUGIN = gpu_cost._importable("jax_cuda12_plugin")  # pylint: disable=protected-access


@pytest.mark.skipif(not _HAS_CUDA_PLUGIN,
                    reason="jax's CUDA plugin (gpu_cost's compiler) is not installed")
def test_a_deviceless_compile_reads_back_as_kernels():
  import subprocess
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
  out = subprocess.run([sys.executable, "-c", _DEVICELESS_SCRIPT], env=env, cwd=root,
                       capture_output=True, text=True, timeout=300, check=True).stdout.split()
  # The loop's matmul: one cuBLAS gemm launched 3 times, 2 * 64 * 32 * 32 FLOPs each.
  assert int(out[-3]) == 1 and int(out[-2]) == 3 and float(out[-1]) == 2 * 64 * 32 * 32


def test_sim_scope_drops_jit_vmap_and_loop_wrappers():
  from experiments import gpu_cost_sim
  name = ("jit(physics)/while/body/closed_call/vmap()/while/body/closed_call/forward/solve/while/"
          "body/jit(_cho_solve)/triangular_solve")
  scope = gpu_cost_sim._jax_scope  # pylint: disable=protected-access
  assert scope(name) == "forward/solve/triangular_solve"
  assert scope("jit(observe)/vmap(vmap())/cond/branch_1_fun/mul") == "mul"


@pytest.mark.parametrize("op_name, module", [
    ("jit(_policy)/ForceSight/depth_decoder/ConvTranspose_3/bhwi,yxoi->bhwyxo/dot_general",
     "depth_decoder"),
    ("jit(_policy)/ForceSight/vit/Transformer/encoderblock_0/CrossAttention_0/norm/reduce_sum",
     "CrossAttention"),
    ("jit(_policy)/ForceSight/vit/Transformer/encoderblock_3/MlpBlock_0/mul", "MlpBlock"),
    ("jit(_policy)/ForceSight/vit/Transformer/encoderblock_1/LayerNorm_2/rsqrt", "LayerNorm"),
    ("jit(_policy)/div", "the rest (preprocessing, embeddings, heads, decode)"),
])
def test_model_stage_kernels_by_module(op_name, module):
  from experiments import gpu_cost_sim
  assert gpu_cost_sim.model_category("gemm", "k", op_name, False) == module


def test_model_config_sets_the_compute_options():
  from experiments import gpu_cost_sim
  config = gpu_cost_sim.model_config("small", 64, "bfloat16", "matmul", "cudnn")
  m = config.model
  assert (m.image_size, m.dtype, m.conv_impl, m.attention_impl) == (64, "bfloat16", "matmul",
                                                                      "cudnn")


def test_collective_counts_count_each_collective_once():
  text = """
  %all-reduce-start = bf16[12]{0} all-reduce-start(%x), channel_id=1, replica_groups={{0,1}}
  %all-reduce-done = bf16[12]{0} all-reduce-done(%all-reduce-start)
  %all-reduce.1 = (f32[4]{0}, f32[8]{0}) all-reduce(%a, %b), channel_id=2, to_apply=%sum
  %all-gather = f32[4,8]{1,0} all-gather(%y), channel_id=3, dimensions={0}
  %add = f32[4]{0} add(%a, %b)
  """
  assert gpu_cost.collective_counts(text) == {
      "all-gather": 1, "all-reduce": 2, "reduce-scatter": 0, "all-to-all": 0,
      "collective-permute": 0}


# A flat vector scaled, then sliced into two leaves (as an optimizer's flat update is applied),
# and the same scaling written whole.
_SLICED_MODULE = """HloModule jit_step, is_scheduled=true

%fused_sliced (param_0.1: f32[1000], param_1.1: f32[10]) -> (f32[10], f32[10]) {
  %param_0.1 = f32[1000]{0} parameter(0)
  %constant.1 = f32[] constant(2)
  %broadcast.1 = f32[1000]{0} broadcast(%constant.1), dimensions={}
  %multiply.1 = f32[1000]{0} multiply(%param_0.1, %broadcast.1)
  %slice.1 = f32[10]{0} slice(%multiply.1), slice={[0:10]}
  %slice.2 = f32[10]{0} slice(%multiply.1), slice={[500:510]}
  %param_1.1 = f32[10]{0} parameter(1)
  %add.1 = f32[10]{0} add(%param_1.1, %slice.1)
  %add.2 = f32[10]{0} add(%param_1.1, %slice.2)
  ROOT %tuple.1 = (f32[10]{0}, f32[10]{0}) tuple(%add.1, %add.2)
}

%fused_whole (param_0.2: f32[1000]) -> f32[1000] {
  %param_0.2 = f32[1000]{0} parameter(0)
  %constant.2 = f32[] constant(2)
  %broadcast.2 = f32[1000]{0} broadcast(%constant.2), dimensions={}
  ROOT %multiply.2 = f32[1000]{0} multiply(%param_0.2, %broadcast.2)
}

ENTRY %main (p0: f32[1000], p1: f32[10]) -> ((f32[10], f32[10]), f32[1000]) {
  %p0 = f32[1000]{0} parameter(0)
  %p1 = f32[10]{0} parameter(1)
  %sliced_fusion = (f32[10]{0}, f32[10]{0}) fusion(%p0, %p1), kind=kLoop, calls=%fused_sliced
  %whole_fusion = f32[1000]{0} fusion(%p0), kind=kLoop, calls=%fused_whole
  ROOT %tuple = ((f32[10]{0}, f32[10]{0}), f32[1000]{0}) tuple(%sliced_fusion, %whole_fusion)
}
"""


def test_elementwise_then_sliced_reads_only_the_slices():
  kernels = _by_name(hlo_roofline.kernels(_SLICED_MODULE))
  # 20 of p0's elements, p1 whole, two 10-element outputs
  assert kernels["sliced_fusion"].bytes == 4 * (20 + 10 + 20)
  assert kernels["whole_fusion"].bytes == 4 * (1000 + 1000)  # the scaled vector is an output
