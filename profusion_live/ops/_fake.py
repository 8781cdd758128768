"""Fake (meta) implementations of the ``torch.ops.profusion`` ops: output shapes, dtypes and devices without
running a kernel, for ``torch.library.opcheck``, FakeTensor tracing and ``torch.compile``. Imported by
:mod:`profusion_live.ops` once the C++ ops are registered."""
from __future__ import annotations

import torch

from profusion_live.ops.structs import REFINE_PACKED, RO_LOOP_PACKED, RO_STEP_PACKED

_lib = "profusion::"


@torch.library.register_fake(_lib + "ro_fitness")
def _ro_fitness(points, particles, scale, pose, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y,
                dim_z, geom, simd, table=None, cache=None, cache_box=None):
    K = particles.shape[0]
    return points.new_empty((K,)), points.new_empty((K,), dtype=torch.int32)


@torch.library.register_fake(_lib + "ro_step")
def _ro_step(points, particles, scale, pose, ref_cam_world, ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y,
             dim_z, geom, max_advantage, simd, table=None, cache=None, cache_box=None):
    return scale.new_empty((RO_STEP_PACKED,))


@torch.library.register_fake(_lib + "ro_sample_points")
def _ro_sample_points(depth, stride, v0, fx, fy, cx, cy, depth_min, depth_max):
    n = torch.library.get_ctx().new_dynamic_size()  # how many pixels are usable is data-dependent
    return depth.new_empty((n, 3))


@torch.library.register_fake(_lib + "ro_loop")
def _ro_loop(depth, fx, fy, cx, cy, depth_min, depth_max, sets, strides, pose, delta, fit, ok, ref_cam_world,
             ref_intr, ref_width, ref_height, tsdf, dim_x, dim_y, dim_z, geom, s0, iterations, early_stop,
             early_trans, early_rot_deg, max_advantage, simd, budget_s, budget_min_iterations, table=None,
             cache=None, cache_box=None):
    return pose.new_empty((RO_LOOP_PACKED,))


@torch.library.register_fake(_lib + "integrate")
def _integrate(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc, max_weight,
               depth_max, mark_stride, carve_stride=0, table=None, bricks=None, cache=None, cache_box=None):
    n = torch.library.get_ctx().new_dynamic_size()  # touched bricks
    return depth.new_empty((n,), dtype=torch.int64)


@torch.library.register_fake(_lib + "integrate_mark")
def _integrate_mark(depth, intr, cam_world, dim_x, dim_y, dim_z, geom, trunc, depth_max, mark_stride,
                    carve_stride=0):
    n = torch.library.get_ctx().new_dynamic_size()  # touched bricks
    return depth.new_empty((n,), dtype=torch.int64)


@torch.library.register_fake(_lib + "integrate_ex")
def _integrate_ex(depth, color, intr, cam_world, tsdf, weight, rgb, dim_x, dim_y, dim_z, geom, trunc, max_weight,
                  depth_max, mark_stride, pix_weight, weight_units, deintegrate, table=None, bricks=None, cache=None,
                  cache_box=None):
    n = torch.library.get_ctx().new_dynamic_size()  # touched bricks
    return depth.new_empty((n,), dtype=torch.int64)


@torch.library.register_fake(_lib + "refine_accumulate")
def _refine_accumulate(points, pose, tsdf, dim_x, dim_y, dim_z, geom, trunc, huber, simd):
    return pose.new_empty((REFINE_PACKED,))


@torch.library.register_fake(_lib + "register_depth")
def _register_depth(depth, depth_intr, T_color_depth, color_intr, color_width, color_height, max_rel_jump,
                    max_extent):
    return depth.new_empty((color_height, color_width))
