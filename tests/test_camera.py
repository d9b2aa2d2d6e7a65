"""The ray-cast RGB-D camera: intrinsics, frames, depth against MuJoCo's OpenGL renderer, vmap."""
import os
import pathlib

import jax
import jax.numpy as jp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from envs import camera as camera_lib

SCENE = pathlib.Path(__file__).parent / "assets" / "camera_sensor_scene.xml"
HEIGHT, WIDTH = 48, 64


@pytest.fixture(scope="module")
def scene():
  mj_model = mujoco.MjModel.from_xml_path(str(SCENE))
  mj_data = mujoco.MjData(mj_model)
  mujoco.mj_forward(mj_model, mj_data)
  cam = camera_lib.RayCamera(mj_model, "d405", HEIGHT, WIDTH)
  render = jax.jit(cam.render)
  mx, dx = mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)
  rgb, depth = render(mx, dx)
  return dict(mj_model=mj_model, mj_data=mj_data, cam=cam, render=render, mx=mx, dx=dx,
              rgb=np.asarray(rgb), depth=np.asarray(depth))


def test_intrinsics_are_d405_scaled_to_render_size(scene):
  full = camera_lib.RayCamera(scene["mj_model"], "d405", 480, 640)
  np.testing.assert_allclose(full.intrinsics, [431.125, 430.667, 311.508, 237.872], rtol=1e-6)
  np.testing.assert_allclose(scene["cam"].intrinsics,
                             [431.125 * 64 / 640, 430.667 * 48 / 480,
                              (311.508 + 0.5) * 64 / 640 - 0.5, (237.872 + 0.5) * 48 / 480 - 0.5],
                             rtol=1e-6)  # pixel centres at integers, as the data pipeline


def test_bad_arguments_raise(scene):
  with pytest.raises(ValueError, match="no camera named"):
    camera_lib.RayCamera(scene["mj_model"], "nope", 8, 8)
  with pytest.raises(ValueError, match="no body named"):
    camera_lib.RayCamera(scene["mj_model"], "d405", 8, 8, exclude_bodies=("nope",))
  with pytest.raises(ValueError, match="near < far"):
    camera_lib.RayCamera(scene["mj_model"], "d405", 8, 8, near=2.0, far=1.0)


def test_render_shapes_and_values(scene):
  rgb, depth = scene["rgb"], scene["depth"]
  assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.dtype == np.uint8
  assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
  assert np.isfinite(depth).all() and (depth >= 0).all()
  hit = depth > 0
  # The table fills the view; the nearest surfaces are the finger roots, about 5 cm away.
  assert hit.mean() > 0.95
  assert depth[hit].min() > 0.03 and depth[hit].max() < 0.5
  assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 20  # shaded, several colours


def test_camera_frame_is_opencv_optical(scene):
  """The table lies ahead (+z); world +x is image right; points project back onto their pixels."""
  cam, dx = scene["cam"], scene["dx"]
  pos, rot = cam.camera_pose(dx)
  np.testing.assert_allclose(np.asarray(rot.T @ rot), np.eye(3), atol=1e-6)
  table_point = np.array([0.0, 0.05, 0.7])
  p_cam = np.asarray(cam.to_camera_frame(table_point, dx))
  assert p_cam[2] > 0
  right = np.asarray(cam.to_camera_frame(table_point + [0.05, 0, 0], dx))
  assert right[0] > p_cam[0]
  u, v = np.asarray(cam.project(p_cam))
  # The depth at that pixel is the point's z-depth (the table is flat there).
  assert scene["depth"][int(round(v)), int(round(u))] == pytest.approx(p_cam[2], abs=3e-3)


def test_in_view_is_ahead_of_the_lens_and_inside_the_image(scene):
  cam = scene["cam"]
  fx, fy, cx, cy = cam.intrinsics
  at_pixel = lambda u, v, z: [(u - cx) * z / fx, (v - cy) * z / fy, z]
  points = np.array([at_pixel(0, 0, 0.3), at_pixel(WIDTH - 0.01, HEIGHT - 0.01, 0.3),
                     at_pixel(WIDTH, 10, 0.3), at_pixel(10, -0.01, 0.3), [0.0, 0.0, -0.3],
                     at_pixel(cx, cy, 1e-6)])
  assert np.asarray(cam.in_view(points)).tolist() == [True, True, False, False, False, True]
  assert cam.in_view(points.reshape(2, 3, 3)).shape == (2, 3)


def test_cylinder_is_seen(scene):
  """mjx.ray skips cylinders; the camera's own intersector must find the can's top cap."""
  m, d, cam = scene["mj_model"], scene["mj_data"], scene["cam"]
  can = m.geom("can").id
  top = d.geom_xpos[can] + d.geom_xmat[can].reshape(3, 3)[:, 2] * m.geom_size[can][1]
  p_cam = np.asarray(cam.to_camera_frame(top, scene["dx"]))
  u, v = np.asarray(cam.project(p_cam))
  assert scene["depth"][int(round(v)), int(round(u))] == pytest.approx(p_cam[2], abs=3e-3)
  can_green = scene["rgb"][int(round(v)), int(round(u))]
  assert can_green[1] > can_green[0] and can_green[1] > can_green[2]


def _gl_depth(mj_model, mj_data, intrinsics):
  from envs import video
  try:
    gl = video.GLCamera(mj_model, "d405", HEIGHT, WIDTH, intrinsics=intrinsics)
  except Exception as e:  # noqa: BLE001 - any GL context failure means no backend here
    pytest.skip(f"no OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")
  with gl:
    return gl.depth(mj_data)


def test_depth_matches_opengl_renderer(scene):
  gl_depth = _gl_depth(scene["mj_model"], scene["mj_data"], scene["cam"].intrinsics)
  depth = scene["depth"]
  both = (depth > 0) & (gl_depth > 0)
  assert both.mean() > 0.95
  err = np.abs(depth - gl_depth)[both]
  assert np.median(err) < 1e-3, f"median |ray - GL| = {np.median(err):.2e} m"
  # Disagreements live only on silhouette edges.
  assert np.mean(err > 5e-3) < 0.05


def test_vmap_over_envs_with_instance_overrides(scene):
  """Per-env geom sizes and colours (as tasks override them) change each env's image."""
  mx, dx, m = scene["mx"], scene["dx"], scene["mj_model"]
  ball = m.geom("ball").id
  sizes = jp.stack([mx.geom_size, mx.geom_size.at[ball, 0].set(0.05)])
  rgbas = jp.stack([mx.geom_rgba, mx.geom_rgba.at[ball].set(jp.array([0.1, 0.1, 0.9, 1.0]))])

  def render_one(size, rgba, d):
    return scene["cam"].render(mx.replace(geom_size=size, geom_rgba=rgba), d)

  batch_d = jax.tree_util.tree_map(lambda x: jp.stack([x, x]), dx)
  rgb, depth = jax.jit(jax.vmap(render_one))(sizes, rgbas, batch_d)
  assert rgb.shape == (2, HEIGHT, WIDTH, 3) and depth.shape == (2, HEIGHT, WIDTH)
  np.testing.assert_allclose(np.asarray(depth[0]), scene["depth"], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(rgb[0]), scene["rgb"])
  grown = np.asarray(depth[1]) != scene["depth"]
  assert grown.sum() > 5  # the bigger ball covers more pixels, nearer the camera
  assert (np.asarray(depth[1])[grown] <= scene["depth"][grown] + 1e-6).all()
  blue = np.asarray(rgb[1])[grown]
  assert (blue[:, 2] > blue[:, 0]).all()


def test_lighting_is_per_env_data(scene):
  """The neutral light renders exactly as no light; a jittered one changes colours, not depth."""
  mx, dx, cam = scene["mx"], scene["dx"], scene["cam"]
  lights = [camera_lib.Lighting.neutral()] + [
      camera_lib.sample_lighting(jax.random.PRNGKey(i), 0.5) for i in range(3)]
  batch = jax.tree_util.tree_map(lambda *x: jp.stack(x), *lights)
  rgb, depth = jax.jit(jax.vmap(lambda light: cam.render(mx, dx, light)))(batch)
  rgb, depth = np.asarray(rgb), np.asarray(depth)
  np.testing.assert_array_equal(rgb[0], scene["rgb"])
  for i in range(1, 4):
    np.testing.assert_allclose(depth[i], scene["depth"], atol=1e-5)  # vmapped: float round-off
    assert np.abs(rgb[i].astype(int) - scene["rgb"]).mean() > 2.0
  gain = np.asarray(batch.gain)
  assert (gain >= 0.5 * 0.875 - 1e-6).all() and (gain <= 1.5 * 1.125 + 1e-6).all()
  np.testing.assert_allclose(np.asarray(batch.ambient + batch.diffuse), 1.0, rtol=1e-6)
  # Brighter light, brighter image (up to saturation).
  brightest = 1 + int(np.argmax(gain[1:].mean(-1)))
  darkest = 1 + int(np.argmin(gain[1:].mean(-1)))
  assert rgb[brightest].mean() > rgb[darkest].mean()


def test_lighting_jitter_is_checked():
  for bad in (-0.1, 1.0, "0.5", None):
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
      camera_lib.sample_lighting(jax.random.PRNGKey(0), bad)
  light = camera_lib.sample_lighting(jax.random.PRNGKey(0), 0.0)
  assert float(light.ambient) == np.float32(camera_lib.DEFAULT_AMBIENT)
  np.testing.assert_array_equal(np.asarray(light.gain), 1.0)


def test_model_without_materials_renders():
  xml = """<mujoco><worldbody>
    <geom type="box" size="0.2 0.2 0.01" rgba="0.8 0.2 0.2 1"/>
    <geom type="cylinder" size="0.05 0.05" pos="0 0 0.06" rgba="0.2 0.8 0.2 1"/>
    <camera name="d405" pos="0 0 0.5"/>
  </worldbody></mujoco>"""
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  cam = camera_lib.RayCamera(m, "d405", 8, 8, intrinsics=(8.0, 8.0, 3.5, 3.5))
  rgb, depth = jax.jit(cam.render)(mjx.put_model(m), mjx.put_data(m, d))
  # The centre rays meet the cylinder's top cap at 0.5 - 0.11 = 0.39 m, outer ones the box, and
  # the corner rays pass beside the box (no return).
  np.testing.assert_allclose(np.asarray(depth)[3:5, 3:5], 0.39, atol=1e-5)
  np.testing.assert_allclose(np.asarray(depth)[1, 1], 0.49, atol=1e-5)
  assert np.asarray(depth)[0, 0] == 0.0
  assert np.asarray(rgb)[4, 4, 1] > np.asarray(rgb)[4, 4, 0]


def test_video_frames_and_mp4(scene, tmp_path):
  """The OpenGL video path renders the wrist view and writes an mp4 with overlays."""
  from envs import video
  import imageio.v2 as imageio
  try:
    frames = video.render_rollout(scene["mj_model"], [scene["mj_data"]] * 3, "d405", 48, 64,
                                  intrinsics=scene["cam"].intrinsics)
  except Exception as e:  # noqa: BLE001 - any GL context failure means no backend here
    pytest.skip(f"no OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")
  assert frames.shape == (3, 48, 64, 3) and frames.dtype == np.uint8 and frames.std() > 5
  marked = video.overlay(frames[0], ["grasp"], points=np.array([[32.0, 24.0]]))
  assert (marked != frames[0]).any()
  path = str(tmp_path / "clip.mp4")
  assert video.write_mp4(path, frames, fps=10, texts=[["t=%d" % i] for i in range(3)]) == 3
  back = imageio.mimread(path)
  assert len(back) == 3 and back[0].shape == (48, 64, 3)
  with pytest.raises(ValueError, match="uint8"):
    video.write_mp4(str(tmp_path / "bad.mp4"), [np.zeros((4, 4, 3), np.float32)])


def test_primitive_caster_matches_mjx_ray():
  """Without meshes the camera casts with MJX's ray_geom in the geoms' frames; mjx.ray, which it
  replaces there, must find the same geom and distance for every ray."""
  xml = SCENE.read_text().replace('type="mesh" mesh="wedge"', 'type="box" size="0.025 0.025 0.02"')
  mj_model = mujoco.MjModel.from_xml_string(xml)
  mj_data = mujoco.MjData(mj_model)
  mujoco.mj_forward(mj_model, mj_data)
  cam = camera_lib.RayCamera(mj_model, "d405", HEIGHT, WIDTH)
  assert not cam._through_mjx_ray  # pylint: disable=protected-access
  mx, dx = mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)
  origin, rot = cam.camera_pose(dx)
  dirs = jp.asarray(cam._rays) @ rot.T  # pylint: disable=protected-access
  cast = lambda f: tuple(map(np.asarray, jax.jit(f)(mx, dx, origin, dirs)))
  t_ours, id_ours = cast(cam._cast_primitives)  # pylint: disable=protected-access
  t_mjx, id_mjx = cast(cam._cast_mjx)  # pylint: disable=protected-access
  # mjx.ray skips cylinders (the camera's own intersector adds them in both paths): here every
  # ray that mjx.ray misses, the primitive caster misses too.
  assert (id_mjx >= 0).mean() > 0.9
  np.testing.assert_array_equal(id_ours, id_mjx)
  np.testing.assert_allclose(t_ours, t_mjx, rtol=1e-5)


def test_mp4_writer_starts_ffmpeg_without_jaxs_fork_warning(tmp_path):
  """ffmpeg is forked and exec'd from a process running jax: the writer keeps jax's deadlock
  warning for forks (armed once a backend is up) out of the output, and writes every frame."""
  import warnings
  from envs import video
  jax.devices()
  frames = np.full((2, 16, 16, 3), 128, np.uint8)
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    assert video.write_mp4(str(tmp_path / "clip.mp4"), frames, fps=10) == 2
  assert not [w for w in caught if "os.fork()" in str(w.message)]
