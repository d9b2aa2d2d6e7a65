"""Object instances: the per-class variants (size, colour, mass) and the model fields they override.

Each of the six object classes has five instances, three seen (training) and two unseen
(held out). An env's task object takes its instance on the scene's one free body, and every class
keeps a static copy (a distractor) with its own instance. The overrides are plain arrays of model
fields that the env applies with `mjx.Model.replace` at every step (`apply_instance`), so a batch
mixes instances without recompiling.
"""
import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco import mjx

from envs import scene
from envs import stretch_constants as sc

# Instances per object class: (size scale x, y, z), rgb, mass factor. First 3 seen, last 2 unseen.
SEEN_VARIANTS = 3
VARIANTS = {
    "apple": [((1.0,) * 3, (0.80, 0.10, 0.10), 1.0), ((0.9,) * 3, (0.55, 0.75, 0.15), 0.8),
              ((1.1,) * 3, (0.70, 0.20, 0.15), 1.3), ((0.95,) * 3, (0.90, 0.75, 0.20), 0.9),
              ((1.05,) * 3, (0.45, 0.05, 0.10), 1.15)],
    "medicine_bottle": [((1, 1, 1), (0.85, 0.50, 0.10), 1.0), ((0.9, 0.9, 1.2), (0.95, 0.95, 0.9), 1.1),
                        ((1.1, 1.1, 0.9), (0.35, 0.55, 0.85), 1.0),
                        ((0.85, 0.85, 1.0), (0.60, 0.35, 0.15), 0.8),
                        ((1.15, 1.15, 1.1), (0.90, 0.85, 0.30), 1.4)],
    "keys": [((1, 1, 1), (0.75, 0.72, 0.50), 1.0), ((1.2, 1, 1), (0.70, 0.70, 0.72), 1.2),
             ((0.9, 1.1, 1), (0.80, 0.60, 0.30), 0.9), ((1.1, 0.9, 1.3), (0.55, 0.55, 0.6), 1.1),
             ((0.85, 1, 1), (0.85, 0.80, 0.60), 0.8)],
    "paperclip": [((1, 1, 1), (0.75, 0.75, 0.80), 1.0), ((1.2, 1, 1), (0.85, 0.20, 0.20), 1.2),
                  ((0.9, 1, 1), (0.20, 0.40, 0.85), 0.9), ((1.1, 1.2, 1), (0.20, 0.70, 0.30), 1.1),
                  ((1.3, 1, 1), (0.90, 0.90, 0.30), 1.3)],
    "hand_sanitizer": [((1, 1, 1), (0.30, 0.60, 0.90), 1.0), ((0.9, 1, 1.1), (0.90, 0.90, 0.95), 1.0),
                       ((1.1, 1.1, 0.9), (0.35, 0.80, 0.50), 1.1),
                       ((0.8, 0.9, 1.2), (0.85, 0.40, 0.60), 0.9),
                       ((1.15, 1.0, 1.0), (0.95, 0.70, 0.25), 1.2)],
    "cup": [((1, 1, 1), (0.90, 0.90, 0.85), 1.0), ((0.9, 0.9, 1.1), (0.20, 0.35, 0.75), 0.9),
            ((1.1, 1.1, 0.9), (0.85, 0.30, 0.25), 1.1), ((0.85, 0.85, 1.2), (0.30, 0.65, 0.35), 0.9),
            ((1.15, 1.15, 1.0), (0.95, 0.80, 0.30), 1.2)],
}


# The model fields that an env's task parameters override (apply_instance), on every engine.
INSTANCE_FIELDS = ("geom_size", "geom_rgba", "body_mass", "body_inertia", "body_pos",
                   "dof_armature", "dof_damping", "body_invweight0", "body_subtreemass")


def free_body_invweight(mass, inertia, armature):
  """MuJoCo's `body_invweight0` (mean inverse mass, mean inverse rotational inertia) of a free body
  with its centre of mass at its origin, diagonal `inertia` and `armature` on all six dofs.
  The constraint solver scales each contact's softness by it, so it follows the instance."""
  return jp.stack([1.0 / (mass + armature), jp.mean(1.0 / (inertia + armature))])


def subtree_mass(body_mass, parent_id) -> jax.Array:
  """MuJoCo's `body_subtreemass` for these body masses. MuJoCo C and Warp divide each subtree's
  centre of mass by the compiled one (MJX-JAX sums body_mass itself): left at the model's value,
  an instance's object of another mass had its dynamics wrong there, and boxes pinched between
  the pads spun up and diverged on C and Warp only."""
  mass = body_mass
  for b in range(len(parent_id) - 1, 0, -1):  # MuJoCo numbers a body after its parent
    mass = mass.at[parent_id[b]].add(mass[b])
  return mass


def class_inertia(mj_model: mujoco.MjModel, index: scene.SceneIndex):
  """(mass (n,), diagonal inertia (n, 3) in the body frame) of each object class's nominal shape,
  from its static copy's compiled inertia (MuJoCo stores it in the principal frame `iquat`)."""
  mass, inertia = [], []
  for b in index.distractor_body:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, mj_model.body_iquat[b])
    rot = rot.reshape(3, 3)
    full = rot @ np.diag(mj_model.body_inertia[b]) @ rot.T
    if not np.allclose(full, np.diag(np.diag(full)), atol=1e-9):
      raise ValueError(f"object class body {b}'s inertia is not axis-aligned: {full.tolist()}")
    mass.append(mj_model.body_mass[b])
    inertia.append(np.diag(full))
  return np.asarray(mass, np.float32), np.asarray(inertia, np.float32)


def apply_instance(model: mjx.Model, params,
                   geom_bounds: "GeomBounds | None" = None) -> mjx.Model:
  """The model with this env's object instances (`params` holds every INSTANCE_FIELDS name, as
  tasks.TaskParams does); with `geom_bounds`, also their bounding spheres and boxes (MuJoCo Warp's
  broad phase culls pairs by them, so a stale bound hides a contact)."""
  model = model.replace(**{name: getattr(params, name) for name in INSTANCE_FIELDS})
  if geom_bounds is None:
    return model
  rbound, half = geom_bounds(params.geom_size)
  aabb = model.geom_aabb.reshape(-1, 2, 3)  # centre, half-size (MJX-JAX keeps them as one row)
  aabb = aabb.at[:, 1].set(jp.where(geom_bounds.primitive[:, None], half, aabb[:, 1]))
  return model.replace(
      geom_rbound=jp.where(geom_bounds.primitive, rbound, model.geom_rbound),
      geom_aabb=aabb.reshape(model.geom_aabb.shape))


class GeomBounds:
  """Bounding-sphere radius and box half-size of each primitive geom from its size, by MuJoCo's
  formulas (checked against the compiled model's own bounds); other geoms keep the model's."""

  def __init__(self, mj_model: mujoco.MjModel):
    kind = np.asarray(mj_model.geom_type)
    g = mujoco.mjtGeom
    self._sphere, self._box = kind == g.mjGEOM_SPHERE, kind == g.mjGEOM_BOX
    self._capsule, self._cylinder = kind == g.mjGEOM_CAPSULE, kind == g.mjGEOM_CYLINDER
    self._ellipsoid = kind == g.mjGEOM_ELLIPSOID
    self.primitive = (self._sphere | self._box | self._capsule | self._cylinder
                      | self._ellipsoid)
    rbound, half = (np.asarray(x) for x in self(jp.asarray(mj_model.geom_size, jp.float32)))
    p = self.primitive
    if not (np.allclose(rbound[p], mj_model.geom_rbound[p], rtol=1e-5, atol=1e-7)
            and np.allclose(half[p], mj_model.geom_aabb[p, 3:], rtol=1e-5, atol=1e-7)
            and np.allclose(mj_model.geom_aabb[p, :3], 0.0)):
      raise ValueError("GeomBounds' formulas do not reproduce this model's geom bounds")

  def __call__(self, size: jax.Array):
    r, h = size[:, 0], size[:, 1]
    rbound = jp.select(
        [self._sphere, self._capsule, self._cylinder, self._ellipsoid],
        [r, r + h, jp.sqrt(r * r + h * h), jp.max(size, axis=1)], jp.linalg.norm(size, axis=1))
    radial = jp.stack([r, r], axis=1)
    half = jp.select(
        [self._sphere[:, None], self._capsule[:, None], self._cylinder[:, None]],
        [jp.stack([r, r, r], 1), jp.concatenate([radial, (r + h)[:, None]], 1),
         jp.concatenate([radial, h[:, None]], 1)], size)
    return rbound, half


class InstanceSampler:
  """Draws each class's instance for a split and builds its model overrides (jit/vmap-able)."""

  def __init__(self, mj_model: mujoco.MjModel, index: scene.SceneIndex):
    self._mj_model, self.index = mj_model, index
    objects = sc.OBJECTS
    if set(VARIANTS) != set(objects):
      raise ValueError(f"VARIANTS names {sorted(VARIANTS)}, the scene's classes are {objects}")
    self._scale = np.array([[v[0] for v in VARIANTS[o]] for o in objects], np.float32)
    self._rgb = np.array([[v[1] for v in VARIANTS[o]] for o in objects], np.float32)
    self._mass = np.array([[v[2] for v in VARIANTS[o]] for o in objects], np.float32)
    self.num_variants = self._scale.shape[1]
    if self._scale.shape != (len(objects), self.num_variants, 3) or not (
        0 < SEEN_VARIANTS < self.num_variants):
      raise ValueError("every class needs the same number of variants, seen and unseen")
    geom = np.array(index.distractor_geom)  # each class's nominal shape
    for g, slot in zip(geom, index.slot_geom):
      if mj_model.geom_type[g] != mj_model.geom_type[slot]:
        raise ValueError(f"the object's geom {slot} for class geom {g} has another type")
    self._half_height = np.array(
        [mj_model.geom_size[g, 0] if mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
         else mj_model.geom_size[g, 2] for g in geom], np.float32)
    self._half_width = mj_model.geom_size[geom, 0].astype(np.float32)
    self._class_mass, self._class_inertia = class_inertia(mj_model, index)
    self._class_armature = np.array([sc.OBJECT_ARMATURE.get(o, 0.0) for o in objects],
                                    np.float32)
    self._class_damping = np.array([sc.OBJECT_DAMPING.get(o, 0.0) for o in objects], np.float32)

  def sample(self, rng: jax.Array, split: jax.Array):
    """(scale (n, 3), rgb (n, 3), mass factor (n,)): one instance of each of the n classes."""
    lo = jp.where(split == 0, 0, SEEN_VARIANTS)
    hi = jp.where(split == 0, SEEN_VARIANTS, self.num_variants)
    variant = jax.random.randint(rng, (len(sc.OBJECTS),), lo, hi)
    rows = jp.arange(len(sc.OBJECTS))
    return (jp.asarray(self._scale)[rows, variant], jp.asarray(self._rgb)[rows, variant],
            jp.asarray(self._mass)[rows, variant])

  def extents(self, scale: jax.Array):
    """(half height (n,), half width (n,)) of each class's instance."""
    return jp.asarray(self._half_height) * scale[:, 2], jp.asarray(self._half_width) * scale[:, 0]

  def overrides(self, object_class: jax.Array, scale: jax.Array, rgb: jax.Array,
                mass: jax.Array) -> dict:
    """The INSTANCE_FIELDS (but body_pos, the task's) for these instances, with the free object
    taking class `object_class`'s."""
    m, idx = self._mj_model, self.index
    geom_size = jp.asarray(m.geom_size, jp.float32)
    geom_rgba = jp.asarray(m.geom_rgba, jp.float32)
    for i, g in enumerate(idx.distractor_geom):  # each class's instance, on its static copy
      is_sphere = m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
      geom_size = geom_size.at[g].multiply(scale[i, 0] if is_sphere else scale[i])
      geom_rgba = geom_rgba.at[g, :3].set(rgb[i])
      for v in idx.distractor_visual_geoms[i]:  # cylinders: (radius, half height)
        geom_size = geom_size.at[v].multiply(jp.stack([scale[i, 0], scale[i, 2], 1.0]))
        geom_rgba = geom_rgba.at[v, :3].set(rgb[i])
    # The object takes its class's instance; its other geoms shrink out of the way.
    for g in idx.object_geoms:
      geom_size = geom_size.at[g].set(jp.full(3, sc.UNUSED_GEOM_HALF_SIZE, jp.float32))
    for i in range(len(sc.OBJECTS)):
      chosen = object_class == i
      pairs = zip((idx.slot_geom[i],) + idx.slot_visual_geoms[i],
                  (idx.distractor_geom[i],) + idx.distractor_visual_geoms[i])
      for slot, copy in pairs:
        geom_size = geom_size.at[slot].set(jp.where(chosen, geom_size[copy], geom_size[slot]))
        geom_rgba = geom_rgba.at[slot].set(jp.where(chosen, geom_rgba[copy], geom_rgba[slot]))
    body = idx.object_body
    body_mass = jp.asarray(m.body_mass, jp.float32).at[body].set(
        jp.asarray(self._class_mass)[object_class] * mass[object_class])
    body_inertia = jp.asarray(m.body_inertia, jp.float32).at[body].set(
        jp.asarray(self._class_inertia)[object_class] * mass[object_class]
        * jp.mean(scale[object_class]) ** 2)
    dofs = np.arange(idx.object_dof, idx.object_dof + 6)
    armature = jp.asarray(self._class_armature)[object_class]
    dof_armature = jp.asarray(m.dof_armature, jp.float32).at[dofs].set(armature)
    dof_damping = jp.asarray(m.dof_damping, jp.float32).at[dofs].set(
        jp.asarray(self._class_damping)[object_class])
    body_invweight0 = jp.asarray(m.body_invweight0, jp.float32).at[body].set(
        free_body_invweight(body_mass[body], body_inertia[body], armature))
    return dict(geom_size=geom_size, geom_rgba=geom_rgba, body_mass=body_mass,
                body_inertia=body_inertia, dof_armature=dof_armature, dof_damping=dof_damping,
                body_invweight0=body_invweight0,
                body_subtreemass=subtree_mass(body_mass, m.body_parentid))
