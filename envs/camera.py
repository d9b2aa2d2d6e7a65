"""Eye-in-hand RGB-D camera: a pure-JAX ray caster over `mjx.Data`.

Every pixel casts one ray through the D405 pinhole model (intrinsics scaled to the render size, in
the OpenCV convention: pixel column u sits at x = (u - cx) / fx). Rays are built with optical z = 1,
so the hit parameter of a ray is its z-depth directly, as in a RealSense depth image.

Each ray is moved into the frame of every geom the camera sees and tested there, with MJX's
`ray_geom` for planes, spheres, capsules and ellipsoids, and tests of its own for boxes (MJX's,
face by face) and cylinders (which `mjx.ray` skips silently); the nearest hit wins. The move into
the geoms' frames is written as products and sums: as a matrix product, which `mjx.ray` uses,
XLA:GPU makes it a cuBLAS gemm with 3 as its inner size, whose (rays, geoms, 3) result is written,
transposed and read back, and the box test's gathers keep it from fusing: together 2/3 of the
render's memory traffic at batch 4096 (PERF.md). A scene with visible meshes goes through
`mjx.ray` (rays x triangles), so keep meshes coarse. The cost is rays x geoms, so hide geoms the
camera never needs with `geomgroup`. Everything is traced from the `mjx.Model` passed to
`render`, so per-env overrides of `geom_size` / `geom_rgba` show up in the image, and the whole
call vmaps over envs.

Frames: MuJoCo cameras look down their -z with +y up; the optical frame is x right, y down,
z forward, so R_world_from_optical = cam_xmat @ diag(1, -1, -1).

Shading is Lambert under a headlight at the camera plus an ambient term. `Lighting` makes the
light per-env data: `sample_lighting` draws its brightness, ambient share and colour tint, so a
dataset can vary the illumination between episodes as real scenes do (`EnvConfig.lighting_jitter`).
"""
from typing import Optional, Sequence, Tuple

from flax import struct
import jax
import jax.numpy as jp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import ray as mjx_ray  # ray_geom: one primitive's test, not exported by mjx
import numpy as np

from envs.stretch_constants import D405_INTRINSICS_640x480  # (fx, fy, cx, cy), the original's
D405_SIZE = (480, 640)  # (height, width)

_OPTICAL_FROM_MUJOCO_CAM = np.diag([1.0, -1.0, -1.0]).astype(np.float32)
_MESH_TYPE = int(mujoco.mjtGeom.mjGEOM_MESH)
_CYLINDER_TYPE = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX_TYPE = int(mujoco.mjtGeom.mjGEOM_BOX)
# The types MJX's `ray_geom` intersects, in `mjx.ray`'s order, so that equal distances pick the same
# geom as there.
_PRIMITIVE_TYPES = tuple(int(t) for t in (
    mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX))
DEFAULT_AMBIENT = 0.35  # the shade of a surface seen edge-on, which the headlight does not reach


@struct.dataclass
class Lighting:
  """The light of one render: a surface of colour c whose normal makes angle a with the view ray
  is drawn as c * (ambient + diffuse * |cos a|) * gain; the background (no return) as sky * gain."""
  ambient: jax.Array  # ()
  diffuse: jax.Array  # ()
  gain: jax.Array     # (3,) RGB: brightness times colour tint

  @classmethod
  def neutral(cls, ambient: float = DEFAULT_AMBIENT) -> "Lighting":
    """White light of unit brightness: renders exactly as a camera without a `Lighting`."""
    return cls(ambient=jp.float32(ambient), diffuse=jp.float32(1.0 - ambient),
               gain=jp.ones(3, jp.float32))


def check_lighting_jitter(jitter: float, name: str = "lighting jitter") -> None:
  if not isinstance(jitter, (int, float, np.floating)) or not 0.0 <= jitter < 1.0:
    raise ValueError(f"{name} must be a number in [0, 1), got {jitter!r}")


def sample_lighting(rng: jax.Array, jitter: float, ambient: float = DEFAULT_AMBIENT) -> Lighting:
  """A random light around `Lighting.neutral(ambient)`; `jitter` in [0, 1) sets how far.

  Brightness is uniform in [1 - jitter, 1 + jitter], the ambient share in ambient x [1 - jitter,
  1 + jitter] (within [0.05, 0.95]), and each RGB channel's tint in [1 - jitter / 4,
  1 + jitter / 4], a white balance as a light's colour temperature shifts it. jitter 0 gives the
  neutral light.
  """
  check_lighting_jitter(jitter)
  if jitter == 0.0:
    return Lighting.neutral(ambient)
  k_brightness, k_ambient, k_tint = jax.random.split(rng, 3)
  uniform = lambda key, shape, half: jax.random.uniform(key, shape, jp.float32, 1.0 - half,
                                                        1.0 + half)
  share = jp.clip(ambient * uniform(k_ambient, (), jitter), 0.05, 0.95)
  gain = uniform(k_brightness, (), jitter) * uniform(k_tint, (3,), jitter / 4)
  return Lighting(ambient=share, diffuse=1.0 - share, gain=gain)


def scaled_intrinsics(height: int, width: int) -> np.ndarray:
  """The D405 640x480 intrinsics scaled to a (height, width) render, as (fx, fy, cx, cy).

  Pixel centres sit at integer coordinates (pixel i covers [i-0.5, i+0.5], as `pixel_rays`
  casts them), so c' = (c+0.5)*s - 0.5: the same convention as the data pipeline's resize
  (fsjax/data/pipeline.py), so a rendered and a resized image of one scene agree.
  """
  fx, fy, cx, cy = D405_INTRINSICS_640x480
  sx, sy = width / D405_SIZE[1], height / D405_SIZE[0]
  return np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5], np.float32)


def pixel_rays(intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
  """(H*W, 3) optical-frame ray directions with z = 1, row-major from the top-left pixel."""
  fx, fy, cx, cy = intrinsics
  v, u = np.mgrid[0:height, 0:width].astype(np.float64)
  rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
  return rays.reshape(-1, 3).astype(np.float32)


def _to_local(xmat, xpos, origin, dirs):
  """A ray origin (3,) and directions (R, 3) in the frames of geoms at (G, 3, 3) xmat and (G, 3)
  xpos, per component: the origin's three (G,) and the directions' three (R, G), R^T (p - x) and
  R^T v as products and sums (no dot, no reduction), so that XLA fuses them into the
  intersection tests (module docstring)."""
  rotate = lambda v, i: v[0] * xmat[:, 0, i] + v[1] * xmat[:, 1, i] + v[2] * xmat[:, 2, i]
  rel = [(origin - xpos)[:, j] for j in range(3)]
  directions = [dirs[:, j:j + 1] for j in range(3)]
  return (tuple(rotate(rel, i) for i in range(3)),
          tuple(rotate(directions, i) for i in range(3)))


def _ray_boxes(size, pnt, vec):
  """Ray parameters of the first hit on a batch of boxes in their local frames (inf = miss), as
  MJX's box test computes them, written out face by face with no gathers or reductions so that
  XLA fuses it with `_to_local`. size: (G, 3) half-sizes; pnt: three (G,), vec: three (R, G)."""
  safe = lambda den: den + mujoco.mjMINVAL * (den == 0)  # mjx.math.safe_div's denominator
  nearest = jp.inf
  for axis, (j, k) in ((0, (1, 2)), (1, (0, 2)), (2, (0, 1))):
    for x in ((size[:, axis] - pnt[axis]) / safe(vec[axis]),
              -((size[:, axis] + pnt[axis]) / safe(vec[axis]))):
      valid = ((jp.abs(pnt[j] + x * vec[j]) <= size[:, j])
               & (jp.abs(pnt[k] + x * vec[k]) <= size[:, k]) & (x >= 0))
      nearest = jp.minimum(nearest, jp.where(valid, x, jp.inf))
  return nearest


def _ray_cylinders(size, pnt, vec):
  """Ray parameters of the first hit on a batch of cylinders, in their local frames (inf = miss).

  size: (G, 2) radius and half-height; pnt, vec: (G, 3) ray origin and direction per cylinder.
  """
  r, h = size[:, 0], size[:, 1]
  a = vec[:, 0] ** 2 + vec[:, 1] ** 2
  b = pnt[:, 0] * vec[:, 0] + pnt[:, 1] * vec[:, 1]
  c = pnt[:, 0] ** 2 + pnt[:, 1] ** 2 - r * r
  disc = b * b - a * c
  safe_a = jp.where(a > mujoco.mjMINVAL, a, 1.0)
  sq = jp.sqrt(jp.maximum(disc, 0.0))
  side_ok = (disc >= 0) & (a > mujoco.mjMINVAL)

  def on_side(t):
    ok = side_ok & (t >= 0) & (jp.abs(pnt[:, 2] + t * vec[:, 2]) <= h)
    return jp.where(ok, t, jp.inf)

  side = jp.minimum(on_side((-b - sq) / safe_a), on_side((-b + sq) / safe_a))
  vz_ok = jp.abs(vec[:, 2]) > mujoco.mjMINVAL
  safe_vz = jp.where(vz_ok, vec[:, 2], 1.0)

  def on_cap(z):
    t = (z - pnt[:, 2]) / safe_vz
    px, py = pnt[:, 0] + t * vec[:, 0], pnt[:, 1] + t * vec[:, 1]
    ok = vz_ok & (t >= 0) & (px * px + py * py <= r * r)
    return jp.where(ok, t, jp.inf)

  return jp.minimum(side, jp.minimum(on_cap(h), on_cap(-h)))


def _local_normals(geom_type, size, p):
  """Outward normals at local hit points p (N, 3) of geoms with the given types and sizes."""
  eps = 1e-9
  unit = lambda x: x / (jp.linalg.norm(x, axis=-1, keepdims=True) + eps)
  plane = jp.broadcast_to(jp.array([0.0, 0.0, 1.0]), p.shape)
  sphere = unit(p)
  axial = jp.clip(p[:, 2], -size[:, 1], size[:, 1])
  capsule = unit(p - jp.stack([jp.zeros_like(axial), jp.zeros_like(axial), axial], -1))
  ellipsoid = unit(p / jp.maximum(size, eps) ** 2)
  on_cap = jp.abs(p[:, 2]) / jp.maximum(size[:, 1], eps) > (
      jp.linalg.norm(p[:, :2], axis=-1) / jp.maximum(size[:, 0], eps))
  cylinder = jp.where(on_cap[:, None], jp.sign(p) * jp.array([0.0, 0.0, 1.0]),
                      unit(p * jp.array([1.0, 1.0, 0.0])))
  face = jp.argmax(jp.abs(p) / jp.maximum(size, eps), axis=-1)
  box = jax.nn.one_hot(face, 3) * jp.sign(p)
  t = geom_type[:, None]
  g = mujoco.mjtGeom
  return jp.select(
      [t == int(g.mjGEOM_PLANE), t == int(g.mjGEOM_SPHERE), t == int(g.mjGEOM_CAPSULE),
       t == int(g.mjGEOM_ELLIPSOID), t == int(g.mjGEOM_CYLINDER), t == int(g.mjGEOM_BOX)],
      [plane, sphere, capsule, ellipsoid, cylinder, box], plane)


class RayCamera:
  """An RGB-D pinhole camera on a named MuJoCo camera, rendered by ray casting in JAX.

  Build it once from the `mujoco.MjModel` (names, geom types and groups are static), then call
  `render(mjx_model, mjx_data)` inside jit/vmap. Depth is z-depth in metres, 0 where no surface lies
  within [near, far]. The camera's own body is always excluded (unless it is the world);
  `exclude_bodies` names more. `geomgroup` is a 6-flag visibility mask as in `mjx.ray`
  (empty = every group).
  """

  def __init__(self, mj_model: mujoco.MjModel, camera: str, height: int, width: int, *,
               intrinsics: Optional[Sequence[float]] = None, near: float = 0.01,
               far: float = 3.0, exclude_bodies: Sequence[str] = (),
               geomgroup: Sequence[int] = (), ambient: float = DEFAULT_AMBIENT,
               sky_rgb: Sequence[float] = (0.62, 0.74, 0.86),
               ground_rgb: Sequence[float] = (0.42, 0.40, 0.38)):
    if height <= 0 or width <= 0:
      raise ValueError(f"image size must be positive, got {height}x{width}")
    if not 0.0 <= near < far:
      raise ValueError(f"need 0 <= near < far, got near={near}, far={far}")
    self.camera_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if self.camera_id < 0:
      names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
      raise ValueError(f"no camera named {camera!r} in the model (cameras: {names})")
    if geomgroup and len(geomgroup) != mujoco.mjNGROUP:
      raise ValueError(f"geomgroup needs {mujoco.mjNGROUP} flags, got {len(geomgroup)}")
    self.height, self.width = int(height), int(width)
    self.near, self.far = float(near), float(far)
    self.ambient = float(ambient)
    self.intrinsics = (np.asarray(intrinsics, np.float32) if intrinsics is not None
                       else scaled_intrinsics(height, width))
    if self.intrinsics.shape != (4,):
      raise ValueError(f"intrinsics must be (fx, fy, cx, cy), got shape {self.intrinsics.shape}")
    self._rays = pixel_rays(self.intrinsics, self.height, self.width)
    self._sky = np.asarray(sky_rgb, np.float32)
    self._ground = np.asarray(ground_rgb, np.float32)

    # The lens sits inside its own body's housing; a camera fixed to the world excludes nothing.
    excluded = {int(mj_model.cam_bodyid[self.camera_id])} - {0}
    for name in exclude_bodies:
      body_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
      if body_id < 0:
        raise ValueError(f"no body named {name!r} to exclude from the camera")
      excluded.add(body_id)
    self._exclude = sorted(excluded) or -1
    self._geomgroup = tuple(int(g) for g in geomgroup)

    visible = ~np.isin(mj_model.geom_bodyid, self._exclude)
    if self._geomgroup:
      visible &= np.asarray(self._geomgroup, bool)[np.clip(mj_model.geom_group, 0, 5)]
    self._cylinders = np.nonzero(visible & (mj_model.geom_type == _CYLINDER_TYPE))[0]
    self._primitives = [(t, np.nonzero(visible & (mj_model.geom_type == t))[0])
                        for t in _PRIMITIVE_TYPES]
    self._primitives = [(t, ids) for t, ids in self._primitives if ids.size]
    # mujoco-mjx releases before ray_geom cast every ray through mjx.ray.
    self._through_mjx_ray = (bool(np.any(visible & (mj_model.geom_type == _MESH_TYPE)))
                             or not hasattr(mjx_ray, "ray_geom"))
    self._geom_type = np.asarray(mj_model.geom_type, np.int32)
    self._geom_matid = np.asarray(mj_model.geom_matid, np.int32)

  # ----------------------------------------------------------------------------------- pose --
  def camera_pose(self, data) -> Tuple[jax.Array, jax.Array]:
    """World position (3,) and R_world_from_optical (3, 3) of the camera."""
    pos = jp.asarray(data.cam_xpos)[self.camera_id]
    xmat = jp.asarray(data.cam_xmat).reshape(-1, 3, 3)[self.camera_id]
    return pos, xmat @ _OPTICAL_FROM_MUJOCO_CAM

  def to_camera_frame(self, points_world: jax.Array, data) -> jax.Array:
    """World points (..., 3) into the camera's optical frame (x right, y down, z forward)."""
    pos, rot = self.camera_pose(data)
    return (jp.asarray(points_world) - pos) @ rot

  def project(self, points_camera: jax.Array) -> jax.Array:
    """Optical-frame points (..., 3) to pixel coordinates (..., 2) as (u, v)."""
    fx, fy, cx, cy = self.intrinsics
    z = points_camera[..., 2]
    safe_z = jp.where(jp.abs(z) > 1e-9, z, 1e-9)
    return jp.stack([fx * points_camera[..., 0] / safe_z + cx,
                     fy * points_camera[..., 1] / safe_z + cy], -1)

  def in_view(self, points_camera: jax.Array) -> jax.Array:
    """(...) bool: the optical-frame points (..., 3) lie ahead of the lens and project inside the
    image (occlusion is not checked)."""
    u, v = jp.moveaxis(self.project(points_camera), -1, 0)
    return ((points_camera[..., 2] > 0) & (u >= 0) & (u < self.width) & (v >= 0)
            & (v < self.height))

  # --------------------------------------------------------------------------------- render --
  def _cast(self, m: mjx.Model, d: mjx.Data, origin, dirs):
    """Nearest hit (t, geom id) per world ray; t = inf and id = -1 on a miss."""
    cast = self._cast_mjx if self._through_mjx_ray else self._cast_primitives
    dist, geom = cast(m, d, origin, dirs)
    if self._cylinders.size:
      ids = self._cylinders
      local_origin, local_dirs = map(lambda c: jp.stack(c, -1), _to_local(
          d.geom_xmat[ids], d.geom_xpos[ids], origin, dirs))
      alpha_ok = self._alpha(m)[ids] > 0
      t = jax.vmap(lambda v: _ray_cylinders(m.geom_size[ids], local_origin, v))(local_dirs)
      t = jp.where(alpha_ok[None], t, jp.inf)
      best = jp.argmin(t, axis=1)
      t_cyl = jp.take_along_axis(t, best[:, None], 1)[:, 0]
      closer = t_cyl < dist
      dist = jp.where(closer, t_cyl, dist)
      geom = jp.where(closer, jp.asarray(ids)[best], geom)
    return dist, geom

  def _cast_primitives(self, m: mjx.Model, d: mjx.Data, origin, dirs):
    """What `_cast_mjx` returns on a scene without meshes, from `ray_geom` per type."""
    alpha_ok = self._alpha(m) != 0  # mjx.ray's test, of the material's alpha where there is one
    dist = jp.full(dirs.shape[:1], jp.inf)
    geom = jp.full(dirs.shape[:1], -1, jp.int32)
    # The nearest of each type, then of the types in order (a running minimum, not one argmin
    # over a concatenation: XLA would write the (rays, geoms) distances out for it).
    for geom_type, ids in self._primitives:
      local_origin, local_dirs = _to_local(d.geom_xmat[ids], d.geom_xpos[ids], origin, dirs)
      if geom_type == _BOX_TYPE:
        t = _ray_boxes(m.geom_size[ids], local_origin, local_dirs)
      else:
        test = jax.vmap(lambda s, p, v, t=geom_type: mjx_ray.ray_geom(s, p, v, t))  # over geoms
        t = jax.vmap(test, in_axes=(None, None, 0))(m.geom_size[ids], jp.stack(local_origin, -1),
                                                    jp.stack(local_dirs, -1))
      t = jp.where(alpha_ok[ids][None], t, jp.inf)
      nearest = jp.argmin(t, axis=1)
      t_type = jp.min(t, axis=1)
      closer = t_type < dist  # ties keep the earlier type's geom, as argmin over them all
      dist = jp.where(closer, t_type, dist)
      geom = jp.where(closer, jp.asarray(ids, jp.int32)[nearest], geom)
    return dist, geom

  def _cast_mjx(self, m: mjx.Model, d: mjx.Data, origin, dirs):
    """Nearest hit (t, geom id) per world ray from `mjx.ray` (every type but cylinders)."""
    # mjx.ray indexes mat_rgba by geom_matid even where the id is -1, which fails on a model
    # without materials: give it one row (never used by a real geom). Its -1 miss becomes inf.
    if m.mat_rgba.shape[0] == 0:
      m = m.replace(mat_rgba=jp.ones((1, 4), jp.float32))
    dist, geom = jax.vmap(lambda v: mjx.ray(m, d, origin, v, self._geomgroup, True,
                                            self._exclude))(dirs)
    return jp.where(geom >= 0, dist, jp.inf), geom

  def _rgba(self, m: mjx.Model) -> jax.Array:
    """(ngeom, 4) colours: the material's where a geom has one (as MuJoCo draws it)."""
    matid = self._geom_matid
    if m.mat_rgba.shape[0] == 0:
      return jp.asarray(m.geom_rgba)
    mat = jp.asarray(m.mat_rgba)[np.maximum(matid, 0)]
    return jp.where((matid >= 0)[:, None], mat, jp.asarray(m.geom_rgba))

  def _alpha(self, m: mjx.Model) -> jax.Array:
    return self._rgba(m)[:, 3]

  def render(self, m: mjx.Model, d: mjx.Data,
             lighting: Optional[Lighting] = None) -> Tuple[jax.Array, jax.Array]:
    """RGB uint8 (H, W, 3) and z-depth float32 (H, W) in metres (0 = no return), under
    `lighting` (default: the neutral light of this camera's ambient share)."""
    if lighting is None:
      lighting = Lighting.neutral(self.ambient)
    origin, rot = self.camera_pose(d)
    rays_optical = jp.asarray(self._rays)
    dirs = rays_optical @ rot.T                   # world directions, optical z = 1
    t, geom = self._cast(m, d, origin, dirs)
    hit = (geom >= 0) & (t >= self.near) & (t <= self.far)
    depth = jp.where(hit, t, 0.0)

    # Lambert shading under a headlight at the camera, from analytic normals at the hit points.
    safe_geom = jp.maximum(geom, 0)
    gmat = d.geom_xmat[safe_geom]
    p_local = jp.einsum("nji,nj->ni", gmat, origin + jp.where(hit, t, 0.0)[:, None] * dirs
                        - d.geom_xpos[safe_geom])
    n_local = _local_normals(jp.asarray(self._geom_type)[safe_geom], m.geom_size[safe_geom],
                             p_local)
    n_world = jp.einsum("nij,nj->ni", gmat, n_local)
    view = dirs / jp.linalg.norm(dirs, axis=-1, keepdims=True)
    lambert = jp.abs(jp.sum(n_world * view, -1))
    is_mesh = jp.asarray(self._geom_type)[safe_geom] == _MESH_TYPE
    lambert = jp.where(is_mesh, self._mesh_lambert(depth), lambert)
    shade = lighting.ambient + lighting.diffuse * lambert
    colour = self._rgba(m)[safe_geom, :3] * shade[:, None] * lighting.gain

    # No return: a soft sky-to-ground gradient over the world-up component of the ray.
    up = jp.clip(0.5 + 0.5 * view[:, 2], 0.0, 1.0)[:, None]
    background = (up * self._sky + (1.0 - up) * self._ground) * lighting.gain
    rgb = jp.where(hit[:, None], colour, background)
    rgb = jp.round(jp.clip(rgb, 0.0, 1.0) * 255.0).astype(jp.uint8)
    return (rgb.reshape(self.height, self.width, 3),
            depth.reshape(self.height, self.width).astype(jp.float32))

  def _mesh_lambert(self, depth_flat: jax.Array) -> jax.Array:
    """|cos| between view rays and normals taken from the depth image (meshes have no analytic
    normal here)."""
    z = depth_flat.reshape(self.height, self.width)
    rays = self._rays.reshape(self.height, self.width, 3)
    pts = rays * z[..., None]
    du, dv = jp.gradient(pts, axis=1), jp.gradient(pts, axis=0)
    n = jp.cross(du, dv)
    n = n / (jp.linalg.norm(n, axis=-1, keepdims=True) + 1e-12)
    view = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return jp.abs(jp.sum(n * view, -1)).reshape(-1)
