"""Image plane-sweep cost volume of CNMNet.

For every reference pixel and every fronto-parallel plane at depth ``z`` (reference camera frame), the
source image is sampled where the back-projected point lands, and the cost is the sum over the three
channels of ``|warped_source - reference|`` (images ImageNet-normalised, as the release does).

Default conventions are the release's (what its weights were trained with):

* pixel coordinates are the integer indices ``u = 0..W-1``, ``v = 0..H-1``;
* ``p = K_s R K_r^-1 [u v 1]^T z + K_s t`` with ``(R, t)`` from ``src_from_ref``;
* ``(x, y) = p_xy / (p_z + 1e-6)``, normalised as ``((x - W/2) / (W/2), (y - H/2) / (H/2))`` and
  sampled by ``grid_sample`` (bilinear, zero padding, ``align_corners=False``).

The release's normalisation is half a pixel off the pixel-centre convention of
``cnmprep.geometry.camera`` (with ``align_corners=False`` pixel ``x`` sits at ``(2x + 1)/W - 1``).
``pixel_convention="centred"`` uses the exact normalisation instead; it is not what the released
weights saw.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cnmprep.errors import InputError, check_shape

__all__ = [
    "build_cost_volume", "build_cost_volume_loop", "PIXEL_CONVENTIONS", "plane_depths", "PlaneSweepConfig",
    "PROJECTION_EPS", "relative_poses", "sampling_grid",
]

PIXEL_CONVENTIONS = ("release", "centred")
PROJECTION_EPS = 1e-6  # the release's guard against division by zero in the perspective division


@dataclass(frozen=True)
class PlaneSweepConfig:
    """Planes of the sweep.

    Attributes:
        num_planes: number D of fronto-parallel planes (release: 64).
        min_inverse_depth: inverse depth of the farthest plane, 1/m (release: 0.1, i.e. 10 m).
        max_inverse_depth: inverse depth of the nearest plane, 1/m (release: 3.0, i.e. 0.333 m).
        pixel_convention: "release" (integer pixel indices, ``(x - W/2)/(W/2)`` normalisation) or
            "centred" (exact pixel-centre normalisation ``(2x + 1)/W - 1``).
    """

    num_planes: int = 64
    min_inverse_depth: float = 0.1
    max_inverse_depth: float = 3.0
    pixel_convention: str = "release"

    def __post_init__(self) -> None:
        if int(self.num_planes) != self.num_planes or self.num_planes < 2:
            raise InputError(f"num_planes: expected an integer >= 2, got {self.num_planes!r}")
        if not 0 < self.min_inverse_depth < self.max_inverse_depth:
            raise InputError("inverse depth range: expected 0 < min_inverse_depth < max_inverse_depth, got "
                             f"{self.min_inverse_depth!r} and {self.max_inverse_depth!r}")
        if self.pixel_convention not in PIXEL_CONVENTIONS:
            raise InputError(f"pixel_convention: expected one of {PIXEL_CONVENTIONS}, got {self.pixel_convention!r}")


def plane_depths(config: PlaneSweepConfig = PlaneSweepConfig(), device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Depths (D,) in metres of the sweep planes, uniform in inverse depth.

    Plane ``i`` sits at ``1 / (min_inverse_depth + i (max_inverse_depth - min_inverse_depth) / (D - 1))``,
    so plane 0 is the farthest (release: 10 m) and plane D-1 the nearest (release: 1/3 m).
    """
    step = (config.max_inverse_depth - config.min_inverse_depth) / (config.num_planes - 1)
    index = torch.arange(config.num_planes, device=device, dtype=torch.float64)
    return (1.0 / (config.min_inverse_depth + index * step)).to(dtype)


def relative_poses(ref_cam_to_world: torch.Tensor, src_cam_to_world: torch.Tensor) -> torch.Tensor:
    """``src_from_ref = inv(src_cam_to_world) @ ref_cam_to_world`` for every source.

    Args:
        ref_cam_to_world: (B, 4, 4) float camera-to-world pose of the reference camera.
        src_cam_to_world: (B, S, 4, 4) float camera-to-world poses of the sources.
    Returns:
        (B, S, 4, 4) transforms taking reference-camera points into each source camera (dtype of the inputs,
        computed in float64).
    Raises:
        InputError: on wrong shapes or non-finite (invalid) poses.
    """
    sizes = check_shape("ref_cam_to_world", ref_cam_to_world, "B 4 4", kind="f", tensor=True)
    check_shape("src_cam_to_world", src_cam_to_world, "B S 4 4", kind="f", tensor=True, sizes=sizes)
    if not (torch.isfinite(ref_cam_to_world).all() and torch.isfinite(src_cam_to_world).all()):
        raise InputError("poses: expected finite camera-to-world matrices, got NaN/inf (an invalid pose); "
                         "windows with invalid poses cannot be swept")
    ref = ref_cam_to_world.to(torch.float64)[:, None]
    src = src_cam_to_world.to(torch.float64)
    return (torch.linalg.inv(src) @ ref).to(ref_cam_to_world.dtype)


def sampling_grid(K_ref: torch.Tensor, K_src: torch.Tensor, src_from_ref: torch.Tensor, depths: torch.Tensor,
                  height: int, width: int, pixel_convention: str = "release") -> torch.Tensor:
    """Normalised sampling coordinates of every (source, plane, pixel), as ``grid_sample`` expects them.

    Args:
        K_ref: (B, 3, 3) intrinsics of the reference image (pixels of the swept image size).
        K_src: (B, S, 3, 3) intrinsics of the source images.
        src_from_ref: (B, S, 4, 4) reference-to-source transforms (metres).
        depths: (D,) plane depths in metres (reference camera z).
        height, width: size of the images in pixels.
        pixel_convention: "release" or "centred" (see the module docstring).
    Returns:
        (B, S, D, H, W, 2) float grid, last axis (x, y) in grid_sample's [-1, 1] coordinates; dtype of ``depths``.
    """
    if pixel_convention not in PIXEL_CONVENTIONS:
        raise InputError(f"pixel_convention: expected one of {PIXEL_CONVENTIONS}, got {pixel_convention!r}")
    dtype = depths.dtype
    device = depths.device
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    pixels = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=0)  # (3, HW)
    K_ref = K_ref.to(device=device, dtype=dtype)
    K_src = K_src.to(device=device, dtype=dtype)
    src_from_ref = src_from_ref.to(device=device, dtype=dtype)
    rotation = src_from_ref[..., :3, :3]
    translation = src_from_ref[..., :3, 3:]
    rays = torch.linalg.inv(K_ref) @ pixels  # (B, 3, HW): K_r^-1 [u v 1]^T
    directions = K_src @ rotation @ rays[:, None]  # (B, S, 3, HW)
    offsets = K_src @ translation  # (B, S, 3, 1)
    b, s = directions.shape[:2]
    d = depths.shape[0]
    # Normalised coordinate g = x 2/W + shift with x = p_x / (p_z + eps) and p_c = a_c z + o_c, so
    # g = ((2/W a_x + shift a_z) z + (2/W o_x + shift (o_z + eps))) / (p_z + eps): the affine parts are folded
    # into the small per-pixel factors, and each grid coordinate costs one write and one in-place division
    # (the (B, S, D, HW) arrays are memory-bound on CPU).
    z = depths[None, None, :, None]
    a_z, o_z = directions[:, :, None, 2], offsets[:, :, None, 2] + PROJECTION_EPS
    denominator = torch.addcmul(o_z, a_z, z)  # p_z + eps, (B, S, D, HW)
    grid = torch.empty(b, s, d, height * width, 2, device=device, dtype=dtype)
    for c, size in ((0, width), (1, height)):
        shift = -1.0 if pixel_convention == "release" else 1.0 / size - 1.0  # (x - W/2)/(W/2) or (2x + 1)/W - 1
        a = directions[:, :, None, c] * (2.0 / size) + shift * a_z
        o = offsets[:, :, None, c] * (2.0 / size) + shift * o_z
        torch.addcmul(o, a, z, out=grid[..., c]).div_(denominator)
    return grid.reshape(b, s, d, height, width, 2)


def build_cost_volume(ref_image: torch.Tensor, src_images: torch.Tensor, K_ref: torch.Tensor,
                      K_src: torch.Tensor, src_from_ref: torch.Tensor,
                      config: PlaneSweepConfig = PlaneSweepConfig()) -> torch.Tensor:
    """Plane-sweep costs of every source against the reference, in one batched ``grid_sample``.

    Args:
        ref_image: (B, C, H, W) float reference image (ImageNet-normalised RGB for the release).
        src_images: (B, S, C, H, W) float source images, same normalisation.
        K_ref: (B, 3, 3) reference intrinsics in pixels of this image size.
        K_src: (B, S, 3, 3) source intrinsics, or (B, 3, 3) shared by all sources.
        src_from_ref: (B, S, 4, 4) reference-to-source transforms (see :func:`relative_poses`).
        config: planes and pixel convention.
    Returns:
        (B, S, D, H, W) costs, dtype of the images: cost[b, s, i] = sum_c |warp(src_s, plane i) - ref|;
        source pixels outside the image read as 0 (zero padding).
    """
    ref_image, src_images, K_src = _check_sweep_inputs(ref_image, src_images, K_ref, K_src, src_from_ref)
    b, s, c, h, w = src_images.shape
    depths = plane_depths(config, device=ref_image.device, dtype=ref_image.dtype)
    d = depths.shape[0]
    grid = sampling_grid(K_ref, K_src, src_from_ref, depths, h, w, config.pixel_convention)
    warped = F.grid_sample(src_images.reshape(b * s, c, h, w), grid.reshape(b * s, d * h, w, 2),
                           mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.reshape(b, s, c, d, h, w)
    if torch.is_grad_enabled() and (src_images.requires_grad or ref_image.requires_grad):
        return (warped - ref_image[:, None, :, None]).abs().sum(dim=2)
    return warped.sub_(ref_image[:, None, :, None]).abs_().sum(dim=2)  # in place: no gradient is needed


def build_cost_volume_loop(ref_image: torch.Tensor, src_images: torch.Tensor, K_ref: torch.Tensor,
                           K_src: torch.Tensor, src_from_ref: torch.Tensor,
                           config: PlaneSweepConfig = PlaneSweepConfig()) -> torch.Tensor:
    """Same maths as :func:`build_cost_volume`, one ``grid_sample`` per plane (the release's style).

    Kept as the reference for the equality test and the benchmark. Same arguments and result.
    """
    ref_image, src_images, K_src = _check_sweep_inputs(ref_image, src_images, K_ref, K_src, src_from_ref)
    b, s, c, h, w = src_images.shape
    depths = plane_depths(config, device=ref_image.device, dtype=ref_image.dtype)
    flat_sources = src_images.reshape(b * s, c, h, w)
    costs = []
    for depth in depths:
        grid = sampling_grid(K_ref, K_src, src_from_ref, depth[None], h, w, config.pixel_convention)
        warped = F.grid_sample(flat_sources, grid.reshape(b * s, h, w, 2), mode="bilinear",
                               padding_mode="zeros", align_corners=False).reshape(b, s, c, h, w)
        costs.append((warped - ref_image[:, None]).abs().sum(dim=2))
    return torch.stack(costs, dim=2)


def _check_sweep_inputs(ref_image, src_images, K_ref, K_src, src_from_ref):
    sizes = check_shape("ref_image", ref_image, "B C H W", kind="f", tensor=True)
    sizes = check_shape("src_images", src_images, "B S C H W", kind="f", tensor=True, sizes=sizes)
    if sizes["S"] < 1:
        raise InputError("src_images: expected at least one source, got 0")
    check_shape("K_ref", K_ref, "B 3 3", kind="f", tensor=True, sizes=sizes)
    if isinstance(K_src, torch.Tensor) and K_src.ndim == 3:
        K_src = K_src[:, None].expand(-1, sizes["S"], -1, -1)
    check_shape("K_src", K_src, "B S 3 3", kind="f", tensor=True, sizes=sizes)
    check_shape("src_from_ref", src_from_ref, "B S 4 4", kind="f", tensor=True, sizes=sizes)
    if src_images.dtype != ref_image.dtype:
        raise InputError(f"src_images: expected dtype {ref_image.dtype} like ref_image, got {src_images.dtype}")
    return ref_image, src_images, K_src
