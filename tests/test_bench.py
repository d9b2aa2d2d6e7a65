"""The benchmarks compare like with like: the torch reference is the same network as fsjax."""
import jax
import numpy as np
import pytest

from experiments import bench_common

torch = pytest.importorskip("torch")


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_torch_reference_has_the_same_parameters(name):
  from experiments import torch_reference
  from fsjax.models import forcesight
  config = bench_common.load_config(name)
  shapes = jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0)))
  fsjax_count = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
  reference = torch_reference.ForceSightReference(bench_common.reference_config(config))
  # mlp_fingertips is in the original checkpoint but unused by its forward pass.
  torch_count = sum(p.numel() for k, p in reference.named_parameters()
                    if not k.startswith("mlp_fingertips"))
  assert fsjax_count == torch_count


def test_random_batch_goals_project_inside_the_image():
  from fsjax import goals
  config = bench_common.load_config("tiny")
  batch = bench_common.random_batch(config, 64, num_prompts=4)
  centroid, _, _ = goals.fingertips_to_goal(batch["goal_fingertips"])
  pixel = np.asarray(goals.project(centroid, batch["intrinsics"]))
  size = config.model.image_size
  assert np.all((pixel >= 0) & (pixel <= size - 1))
  assert batch["rgb"].dtype == np.uint8 and batch["rgb"].shape == (64, size, size, 3)


def test_solver_pairs_parse_and_bad_ones_raise():
  assert bench_common.parse_solvers(["6:6", "2:4"]) == [(6, 6), (2, 4)]
  for bad in ("6", "6:x", "0:3", "3:0", "1:2:3"):
    with pytest.raises(ValueError, match="iterations"):
      bench_common.parse_solvers([bad])


def test_expert_batch_covers_every_task_on_both_splits():
  from envs import tasks
  ids, task_ids, split_ids = bench_common.expert_batch(2)
  np.testing.assert_array_equal(ids, np.arange(2 * tasks.NUM_TASKS))
  for split in (0, 1):
    np.testing.assert_array_equal(np.sort(task_ids[split_ids == split]),
                                  np.arange(tasks.NUM_TASKS))


def test_gelu_rows_time_every_form_both_ways():
  from experiments import bench_roofline
  rows = bench_roofline.gelu_rows((64, 32), copy_gbs=100.0)
  assert [(r[0], r[1]) for r in rows] == [(name, direction) for name in bench_roofline.GELU_FORMS
                                          for direction in ("forward", "backward")]
  assert all(float(r[2]) > 0 and np.isfinite(float(r[4])) for r in rows)
  x = jax.numpy.linspace(-6, 6, 97)
  gelu = bench_roofline.GELU_FORMS["erfc in fp32, custom backward (lean.gelu to 2026-12-22)"]
  np.testing.assert_allclose(jax.grad(lambda v: gelu(v).sum())(x),
                             jax.grad(lambda v: jax.nn.gelu(v, approximate=False).sum())(x),
                             rtol=1e-5, atol=1e-6)


def test_two_cotangent_rows_time_each_form_and_the_forms_agree():
  from experiments import bench_roofline
  rows = bench_roofline.two_cotangent_rows((16, 64), copy_gbs=100.0)
  assert [r[0] for r in rows] == list(bench_roofline.TWO_COTANGENT_FORMS)
  assert all(float(r[1]) > 0 and np.isfinite(float(r[3])) for r in rows)
  x, y, g_s, g_a, scale, bias = bench_roofline._add_norm_inputs((16, 64))
  g_b = jax.numpy.flip(g_a, 0)
  grads = []
  for form, apart in bench_roofline.TWO_COTANGENT_FORMS.values():
    _, vjp = jax.vjp(form, x, y, scale, bias)
    grads.append(vjp((g_s, (g_a, g_b) if apart else g_a + g_b)))
  for other in grads[1:]:  # bf16 stream: the forms differ by the order of their fp32 sums
    for got, want in zip(other, grads[0]):
      np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32),
                                 rtol=2e-2, atol=0.1)


def test_add_norm_rows_time_both_forms_both_ways():
  from experiments import bench_roofline
  rows = bench_roofline.add_norm_rows((16, 64), copy_gbs=100.0)
  assert [(r[0], r[1]) for r in rows] == [(name, direction) for name in bench_roofline.ADD_NORM_FORMS
                                          for direction in ("forward", "backward")]
  assert all(float(r[2]) > 0 and np.isfinite(float(r[4])) for r in rows)


def test_attention_rows_time_each_impl_and_agree_with_xla():
  from experiments import bench_roofline
  rows = bench_roofline.attention_rows((1, 70, 67, 1, 16), matmul_tflops=1.0)
  names = list(bench_roofline.attention_forms(70, 67))
  assert [(r[0], r[1]) for r in rows] == [(name, direction) for name in names
                                          for direction in ("forward", "forward+backward")]
  for row in rows:
    if "cudnn" in row[0] and jax.default_backend() == "cpu":  # cuDNN's kernel needs a GPU
      assert row[2] == "RuntimeError" and row[3:] == ["", "", ""]
      continue
    assert float(row[2]) > 0 and np.isfinite(float(row[4]))
    assert float(row[5]) < 0.02  # bf16, against XLA's einsums, the real rows only
