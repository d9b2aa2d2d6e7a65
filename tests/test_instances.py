"""Object instances: each split's variants, the overrides they make, and MuJoCo's own values."""
import jax
import jax.numpy as jp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import instances
from envs import scene
from envs import stretch_constants as sc
from envs import tasks


@pytest.fixture(scope="module")
def mj_model():
  return mujoco.MjModel.from_xml_path(str(sc.SCENE_XML))


@pytest.fixture(scope="module")
def sampler(mj_model):
  return instances.InstanceSampler(mj_model, scene.scene_index(mj_model))


def test_each_split_draws_only_its_own_variants(sampler):
  draw = jax.jit(jax.vmap(sampler.sample, (0, None)), static_argnums=1)
  rngs = jax.random.split(jax.random.PRNGKey(0), 300)
  for split, variants in ((0, slice(0, instances.SEEN_VARIANTS)),
                          (1, slice(instances.SEEN_VARIANTS, None))):
    scale, rgb, mass = (np.asarray(x) for x in draw(rngs, split))
    assert scale.shape == (300, len(sc.OBJECTS), 3) and mass.shape == (300, len(sc.OBJECTS))
    for i, name in enumerate(sc.OBJECTS):
      table = instances.VARIANTS[name][variants]
      drawn = {(tuple(np.round(s, 5)), tuple(np.round(c, 5)), round(float(f), 5))
               for s, c, f in zip(scale[:, i], rgb[:, i], mass[:, i])}
      allowed = {(tuple(np.round(np.asarray(s, np.float32), 5)),
                  tuple(np.round(np.asarray(c, np.float32), 5)), round(float(np.float32(f)), 5))
                 for s, c, f in table}
      assert drawn == allowed, (name, split)  # only its own, and in 300 draws every one of them


def test_the_object_takes_its_class_instance_and_the_rest_shrink(mj_model, sampler):
  index = sampler.index
  scale, rgb, mass = sampler.sample(jax.random.PRNGKey(3), 1)
  for i, name in enumerate(sc.OBJECTS):
    out = {k: np.asarray(v) for k, v in sampler.overrides(jp.int32(i), scale, rgb, mass).items()}
    assert set(out) == set(instances.INSTANCE_FIELDS) - {"body_pos"}
    slot, copy = index.slot_geom[i], index.distractor_geom[i]
    np.testing.assert_array_equal(out["geom_size"][slot], out["geom_size"][copy])
    np.testing.assert_array_equal(out["geom_rgba"][slot, :3], np.asarray(rgb[i]))
    for g in set(index.object_geoms) - {slot, *index.slot_visual_geoms[i]}:
      np.testing.assert_array_equal(out["geom_size"][g], np.float32(sc.UNUSED_GEOM_HALF_SIZE))
    body = index.object_body
    nominal = mj_model.body_mass[index.distractor_body[i]]
    np.testing.assert_allclose(out["body_mass"][body], nominal * float(mass[i]), rtol=1e-6)
    np.testing.assert_allclose(out["body_subtreemass"][0], out["body_mass"].sum(), rtol=1e-5)
    dofs = slice(index.object_dof, index.object_dof + 6)
    np.testing.assert_array_equal(out["dof_armature"][dofs],
                                  np.float32(sc.OBJECT_ARMATURE.get(name, 0.0)))
    assert all(np.isfinite(v).all() for v in out.values()), name


def test_task_sampler_uses_the_instance_overrides(mj_model, sampler):
  index = sampler.index
  rng, task = jax.random.PRNGKey(5), tasks.task_id("pick_cup")
  params = tasks.TaskSampler(mj_model, index).sample_task(rng, task, 0)[0]
  keys = jax.random.split(rng, 8)  # sample_task draws the instances with its second key
  expected = sampler.overrides(jp.int32(sc.OBJECTS.index("cup")), *sampler.sample(keys[1], 0))
  for name, value in expected.items():
    np.testing.assert_array_equal(np.asarray(getattr(params, name)), np.asarray(value), name)


def test_instance_bounds_match_a_model_compiled_at_that_size(mj_model):
  """instances.GeomBounds gives a resized object the bounds that MuJoCo compiles for that size
  (Warp's broad phase culls by them), and leaves every other geom's bounds as they are."""
  bounds = instances.GeomBounds(mj_model)
  scale = {"apple": 1.15, "cup": 1.1, "keys": 0.9}
  size = np.array(mj_model.geom_size)
  spec = mujoco.MjSpec.from_file(str(sc.SCENE_XML))
  for name, factor in scale.items():
    g = mj_model.geom(name).id
    size[g] *= factor
    spec.geom(name).size = size[g]
  resized = spec.compile()
  rbound, half = (np.asarray(x) for x in bounds(jp.asarray(size, jp.float32)))
  p = bounds.primitive
  np.testing.assert_allclose(rbound[p], resized.geom_rbound[p], rtol=1e-5)
  np.testing.assert_allclose(half[p], resized.geom_aabb[p, 3:], rtol=1e-5)
  assert not p[mj_model.geom("table_plane").id]
  model = mjx.put_model(mj_model)
  params = tasks.TaskParams(**{f: None for f in tasks.TaskParams.__dataclass_fields__}).replace(
      geom_size=jp.asarray(size, jp.float32), geom_rgba=model.geom_rgba,
      body_mass=model.body_mass, body_inertia=model.body_inertia, body_pos=model.body_pos)
  bounded = instances.apply_instance(model, params, bounds)
  np.testing.assert_allclose(np.asarray(bounded.geom_rbound)[p], resized.geom_rbound[p], rtol=1e-5)
  np.testing.assert_allclose(np.asarray(bounded.geom_aabb), resized.geom_aabb, rtol=1e-5, atol=1e-6)
  # MJX-JAX's default: no bounds given, none changed.
  assert instances.apply_instance(model, params).geom_rbound is model.geom_rbound


def test_free_body_invweight_is_mujocos():
  # The task's object takes each class's mass, inertia and armature per env; its contact softness
  # follows through the inverse weights MuJoCo would compile for that body.
  model = mujoco.MjModel.from_xml_string("""<mujoco><worldbody><body pos="0 0 1">
      <joint type="free" armature="3e-5"/>
      <inertial pos="0 0 0" mass="0.04" diaginertia="2e-6 5e-6 6e-6"/>
      </body></worldbody></mujoco>""")
  expected = model.body_invweight0[1]
  got = instances.free_body_invweight(0.04, np.array([2e-6, 5e-6, 6e-6]), 3e-5)
  np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)


def test_the_objects_compiled_bounds_hold_every_instance(mj_model):
  # MuJoCo C culls pairs by each body's box compiled from the model's geom sizes (bvh_aabb),
  # whatever size an env gives them: the task's object's box must hold every class's largest
  # instance, or C misses contacts of a large one until it sinks in.
  index = scene.scene_index(mj_model)
  body_half = mj_model.bvh_aabb[mj_model.body_bvhadr[index.object_body], 3:]
  for i, name in enumerate(sc.OBJECTS):
    size = mj_model.geom_size[index.distractor_geom[i]]
    scale = np.array([v[0] for v in instances.VARIANTS[name]])
    if mj_model.geom_type[index.distractor_geom[i]] == mujoco.mjtGeom.mjGEOM_SPHERE:
      half = np.full(3, (size[0] * scale[:, 0]).max())
    else:
      half = (size * scale).max(0)
    assert (half <= body_half + 1e-4).all(), (name, half, body_half)


def test_subtree_mass_is_mujocos(mj_model):
  mass = instances.subtree_mass(jax.numpy.asarray(mj_model.body_mass), mj_model.body_parentid)
  np.testing.assert_allclose(np.asarray(mass), mj_model.body_subtreemass, rtol=1e-5)
