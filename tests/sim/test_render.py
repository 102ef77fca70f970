import numpy as np
import jax
import pytest
import trimesh

from broncho_jax.sim import appearance, planner, render
from broncho_jax.sim.scene import scene_from_tree, lumen_sdf

CFG = render.RenderConfig()


@pytest.fixture(scope="module")
def poses(small_tree):
  scene = scene_from_tree(small_tree)
  from broncho_jax.sim import airway_gen
  branch = airway_gen.plan_target_branches(small_tree, ("RB4",))["RB4"]
  plan = planner.make_plan(small_tree, scene, "RB4", branch)
  return scene, plan


def _render(scene, pos, rot, style="real", seed=0):
  keys = jax.random.split(jax.random.key(seed), len(pos))
  params = appearance.appearance_for_domain("phantom", 0) if style == "real" else appearance.virtual_appearance()
  return render.render_frames(scene, pos, rot, params, keys, cfg=CFG, style=style)


def test_shapes_dtypes_range_and_determinism(poses):
  scene, plan = poses
  pos, rot = plan.subgoal_positions[:3], plan.subgoal_rotations[:3]
  img, depth = _render(scene, pos, rot)
  assert img.shape == (3, 64, 85, 3) and img.dtype == np.float32
  assert depth.shape == (3, 64, 85)
  assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
  again, _ = _render(scene, pos, rot)
  np.testing.assert_array_equal(np.asarray(img), np.asarray(again))
  other_noise, _ = _render(scene, pos, rot, seed=1)
  assert not np.array_equal(np.asarray(img), np.asarray(other_noise))
  virt, vdepth = _render(scene, pos, rot, style="virtual")
  np.testing.assert_allclose(np.asarray(vdepth), np.asarray(depth), atol=1e-4)  # same geometry, other look
  assert np.abs(np.asarray(virt) - np.asarray(img)).mean() > 0.02
  u8 = render.to_uint8(img)
  assert u8.dtype == np.uint8


def test_lumen_ahead_is_darker_than_the_wall(poses):
  scene, plan = poses
  img, depth = _render(scene, plan.subgoal_positions[:1], plan.subgoal_rotations[:1])
  lum, d = np.asarray(img[0]).mean(-1), np.asarray(depth[0])
  far, near = d > np.quantile(d, 0.8), d < np.quantile(d, 0.2)
  assert lum[far].mean() < 0.6 * lum[near].mean()


def test_hit_points_lie_on_the_wall(poses):
  scene, plan = poses
  pos, rot = plan.subgoal_positions[2:3], plan.subgoal_rotations[2:3]
  _, depth = _render(scene, pos, rot)
  rays = CFG.camera.ray_directions().reshape(-1, 3) @ rot[0].T
  pts = pos[0] + rays * np.asarray(depth[0]).reshape(-1, 1)
  sdf = np.asarray(jax.vmap(lambda x: lumen_sdf(scene, x))(pts))
  hit = np.asarray(depth[0]).reshape(-1) < CFG.far_mm - 1
  assert np.median(np.abs(sdf[hit])) < 0.05


def test_depth_matches_trimesh_ray_casting(small_tree, poses):
  """Outside reference: first hits on the watertight mesh of the same tree (trimesh + embree)."""
  from broncho_jax.sim import mesh_io
  scene, plan = poses
  mesh = mesh_io.tree_to_mesh(small_tree, sections=48)
  pos, rot = plan.subgoal_positions[1:2], plan.subgoal_rotations[1:2]
  _, depth = _render(scene, pos, rot)
  rays = CFG.camera.ray_directions().reshape(-1, 3) @ rot[0].T
  origins = np.repeat(pos, len(rays), 0)
  locs, ray_idx, _ = mesh.ray.intersects_location(origins, rays, multiple_hits=False)
  ours = np.asarray(depth[0]).reshape(-1)[ray_idx]
  theirs = np.linalg.norm(locs - origins[ray_idx], axis=1)
  ok = ours < CFG.far_mm - 1
  rel = np.abs(ours[ok] - theirs[ok]) / theirs[ok]
  # Faceted mesh, blended joints: most rays agree to a few percent, and the rest are carina rims.
  assert np.median(rel) < 0.03 and np.mean(rel < 0.1) > 0.9


def test_invalid_style_rejected(poses):
  scene, plan = poses
  with pytest.raises(ValueError, match="style"):
    _render(scene, plan.subgoal_positions[:1], plan.subgoal_rotations[:1], style="cartoon")


def test_domains_differ_and_unknown_domain_fails():
  a, b = appearance.appearance_for_domain("phantom", 0), appearance.appearance_for_domain("invivo", 0)
  assert not np.allclose(np.asarray(a.base_rgb), np.asarray(b.base_rgb))
  with pytest.raises(ValueError, match="unknown domain"):
    appearance.appearance_for_domain("mars", 0)


def test_respiration_scale_equals_rendering_the_scaled_airway(poses):
  from broncho_jax.sim.scene import scale_scene
  scene, plan = poses
  pos, rot = plan.subgoal_positions[3:4], plan.subgoal_rotations[3:4]
  center = np.asarray(plan.path.points[0])
  keys = jax.random.split(jax.random.key(0), 1)
  virt = appearance.virtual_appearance()
  _, d_warp = render.render_frames(scene, pos, rot, virt, keys, np.asarray([1.04]), center, cfg=CFG, style="virtual")
  _, d_scaled = render.render_frames(scale_scene(scene, center, 1.04), pos, rot, virt, keys, cfg=CFG,
                                     style="virtual")
  # Equal up to culling (its look-ahead is in rest units in one, world units in the other) and the fixed
  # escape depth of rays into culled lumen.
  close = np.isclose(np.asarray(d_warp), np.asarray(d_scaled), rtol=1e-3, atol=1e-3)
  assert close.mean() > 0.95
  _, d_rest = render.render_frames(scene, pos, rot, virt, keys, cfg=CFG, style="virtual")
  assert np.abs(np.asarray(d_rest) - np.asarray(d_warp)).mean() > 0.05


def test_fast_mode_with_analytic_normals_is_close(poses):
  import dataclasses
  scene, plan = poses
  pos, rot = plan.subgoal_positions[:4], plan.subgoal_rotations[:4]
  keys = jax.random.split(jax.random.key(0), 4)
  virt = appearance.virtual_appearance()
  smooth, d_smooth = render.render_frames(scene, pos, rot, virt, keys, cfg=CFG, style="virtual")
  sharp, d_sharp = render.render_frames(scene, pos, rot, virt, keys, cfg=dataclasses.replace(CFG, refine_steps=0),
                                        style="virtual")
  # Only the blended joints differ: the walls elsewhere are the same surface with the same normals.
  assert np.abs(np.asarray(smooth) - np.asarray(sharp)).mean() < 0.02
  assert np.median(np.abs(np.asarray(d_smooth) - np.asarray(d_sharp))) < 0.01
