"""Pinhole cameras: p = K [R | t] P (thesis eq. 5.1) and the virtual camera.

    >>> from gesture_jax.kinematics import camera, fk
    >>> cam = camera.default_camera()                  # virtual camera, ch. 5.3
    >>> uv = camera.project(fk.rest_pose(), cam.K, cam.R, cam.t)   # [14, 2] pixels
    >>> kinect = camera.kinect_v2_camera(distance_m=3.5)           # 1920x1080 benchmark camera

Conventions. World points are in the body frame of `fk` (x forward, y to the
subject's left, z up, hip centre at the origin). Camera coordinates follow
OpenCV: x to the image right, y down, z along the optical axis. `R` maps body
to camera coordinates and `t` is the body origin in camera coordinates:
P_cam = R P + t. A camera "facing the subject" stands at +x and looks along
-x, so the subject's left appears on the image's right.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gesture_jax.kinematics import body

# Kinect V2 colour camera (the thesis's sensor), 1920 x 1080: the default
# intrinsics of libfreenect2 (Freenect2Device::ColorCameraParams), about 84
# degrees horizontal field of view.
KINECT_V2_FOCAL_PX = 1081.37
KINECT_V2_PRINCIPAL_POINT = (959.5, 539.5)
KINECT_V2_IMAGE_SIZE = (1920, 1080)

# Rows are the camera axes in body coordinates: image right = subject's left
# (+y), image down = -z, optical axis = -x (towards the subject).
R_FACING_SUBJECT = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], np.float32)
R_FACING_SUBJECT.setflags(write=False)

# The smallest depth a point may have before projection divides by it.
MIN_DEPTH_M = 1e-3


class Camera(NamedTuple):
  """A pinhole camera (a pytree of arrays; pass it through jit).

  Attributes:
    K: [3, 3] intrinsics [[fx, s, px], [0, fy, py], [0, 0, 1]] (eq. 5.1).
    R: [3, 3] rotation body -> camera.
    t: [3] translation (body origin in camera coordinates), metres.
  """
  K: jnp.ndarray
  R: jnp.ndarray
  t: jnp.ndarray

  @property
  def focal(self):
    """Mean focal length in pixels, (fx + fy) / 2."""
    return 0.5 * (self.K[..., 0, 0] + self.K[..., 1, 1])


def intrinsics(focal, principal_point, skew: float = 0.0) -> np.ndarray:
  """K of eq. 5.1 from a focal length (f or (fx, fy)), (px, py) and skew s."""
  fx, fy = (focal, focal) if np.ndim(focal) == 0 else focal
  px, py = principal_point
  return np.array([[fx, skew, px], [0.0, fy, py], [0.0, 0.0, 1.0]], np.float32)


def extrinsics_facing_subject(position) -> tuple[np.ndarray, np.ndarray]:
  """[R | t] of a camera at `position` (body frame, metres) looking along -x."""
  c = np.asarray(position, np.float64)
  R = R_FACING_SUBJECT.astype(np.float64)
  return R.astype(np.float32), (-R @ c).astype(np.float32)


def camera_centre(cam: Camera):
  """[..., 3] position of the camera in the body frame: -R^T t."""
  return -jnp.einsum('...ji,...j->...i', cam.R, cam.t)


def project(points, K, R, t):
  """Pinhole projection p = K [R | t] P (eq. 5.1).

  Args:
    points: [..., N, 3] body-frame points in metres.
    K: [..., 3, 3] intrinsics.
    R: [..., 3, 3] rotation body -> camera.
    t: [..., 3] translation.

  Returns:
    [..., N, 2] pixel coordinates (u, v). Depths below MIN_DEPTH_M (points
    at or behind the camera centre) are clamped to it, so the result stays
    finite; `depth` tells which points are in front.
  """
  uvw = _apply(K, _apply(R, points) + t[..., None, :])
  z = jnp.maximum(uvw[..., 2:3], MIN_DEPTH_M)
  return uvw[..., :2] / z


def _apply(M, v, axis=-1):
  """M [..., 3, 3] times each 3-vector of v along `axis` (-1: v [..., N, 3];
  -2: v [..., N, 3, P], one vector per column). Written out as three
  multiply-adds per row: a sum over a broadcast axis becomes a reduction
  that XLA:CPU runs several times slower for these tiny shapes."""
  if axis == -1:
    m = M[..., None, :, :]  # [..., 1, 3, 3]
    rows = [
        m[..., i, 0] * v[..., 0] + m[..., i, 1] * v[..., 1] + m[..., i, 2] * v[..., 2]
        for i in range(3)
    ]
    return jnp.stack(rows, axis=-1)
  m = M[..., None, :, :, None]  # [..., 1, 3, 3, 1]
  rows = [
      m[..., i, 0, :] * v[..., 0, :] + m[..., i, 1, :] * v[..., 1, :] +
      m[..., i, 2, :] * v[..., 2, :] for i in range(3)
  ]
  return jnp.stack(rows, axis=-2)


def project_and_jacobian(points, jacobian, K, R, t):
  """`project` and its Jacobian, given the points' Jacobian.

  Args:
    points: [..., N, 3] body-frame points.
    jacobian: [..., N, 3, P] d points / d parameters.
    K, R, t: as in `project`.

  Returns:
    uv [..., N, 2] and d uv / d parameters [..., N, 2, P].
  """
  C = jnp.einsum('...ij,...jk->...ik', K, R)
  uvw = _apply(C, points) + jnp.einsum('...ij,...j->...i', K, t)[..., None, :]
  # d uvw = C d points, for each parameter column.
  duvw = _apply(C, jacobian, axis=-2)
  z = jnp.maximum(uvw[..., 2:3], MIN_DEPTH_M)
  uv = uvw[..., :2] / z
  duv = (duvw[..., :2, :] - uv[..., :, None] * duvw[..., 2:3, :]) / z[..., None]
  duv = jnp.where((uvw[..., 2:3] > MIN_DEPTH_M)[..., None], duv, 0.0)
  return uv, duv


def depth(points, R, t):
  """[..., N] depth (camera z) of body-frame points."""
  return jnp.einsum('...j,...nj->...n', R[..., 2, :], points) + t[..., None, 2]


def default_camera(bones: body.Bones = body.DEFAULT_BONES, *, focal: float = KINECT_V2_FOCAL_PX,
                   image_size: tuple[int,
                                     int] = KINECT_V2_IMAGE_SIZE, margin: float = 1.05) -> Camera:
  """The virtual camera of ch. 5.3.

  It faces the model at neck level (the camera centre is at height
  `bones.trunk` above the hip centre), with the principal point at the image
  centre, at the distance that keeps the fully stretched model inside the
  image. Bounds on any pose within the limits, from the bone chains: above
  the neck at most `up` = max(arm reach w + ua + fa, head); below it at most
  `down` = trunk + h + th + sh; sideways at most `side` = max(w + ua + fa +
  trunk (a leaning trunk), h + th + sh); nearer the camera than the hip
  centre by at most `near` = max(w + ua + fa + trunk, h + th + sh). The image
  holds the model when f max(up, down) / (D - near) <= H / 2 and
  f side / (D - near) <= W / 2; D is that bound times `margin`.

  Args:
    bones: the model's bone lengths.
    focal: focal length in pixels (put the real camera's here, ch. 5.3).
    image_size: (width, height) of the virtual image.
    margin: factor >= 1 on the distance.

  Returns:
    Camera with K, R, t.
  """
  width, height = image_size
  b = bones
  arm = b.shoulder_half_width + b.upper_arm + b.forearm
  leg = b.hip_half_width + b.thigh + b.shank
  up = max(arm, float(np.hypot(b.head_depth, b.head_height)))
  down = b.trunk + leg
  side = max(arm + b.trunk, leg)
  near = max(arm + b.trunk, leg)
  d = near + focal * max(side / (width / 2), max(up, down) / (height / 2))
  d *= margin
  K = intrinsics(focal, ((width - 1) / 2, (height - 1) / 2))
  R, t = extrinsics_facing_subject((d, 0.0, bones.trunk))
  return Camera(jnp.asarray(K), jnp.asarray(R), jnp.asarray(t))


def at_observed_distance(cam: Camera, size_px, bones: body.Bones = body.DEFAULT_BONES,
                         size_m=None) -> Camera:
  """The virtual camera moved to where the model looks as large as the subject.

  Same intrinsics and orientation, at neck level, at the distance
  D = f * size_m / size_px at which a model length of `size_m` metres
  (default: the upright trunk, `bones.trunk`) projects to the observed
  `size_px` pixels. With the real camera's K this reproduces the real
  perspective (how much nearer limbs grow), which a fixed distance
  (`default_camera`) gets wrong for subjects nearer or farther than it.
  Frames framed by the upper body (no hips) pass their reference's scale and
  `normalize.reference_size_m` (`objective.frame_cameras`).

  Args:
    cam: the virtual camera (its K and R are kept).
    size_px: [...] observed length in pixels (> 0): by default the
      hip-centre-to-neck length.
    bones: the model's bone lengths.
    size_m: [...] (broadcasting with size_px) the model length that
      `size_px` measures, metres; default `bones.trunk`.

  Returns:
    Camera with leading shape [...].
  """
  size_px = jnp.asarray(size_px)
  size_m = bones.trunk if size_m is None else size_m
  d = cam.focal * size_m / jnp.maximum(size_px, 1e-6)
  centre = jnp.stack([d, jnp.zeros_like(d), jnp.zeros_like(d) + bones.trunk], axis=-1)
  R = jnp.broadcast_to(cam.R, d.shape + (3, 3))
  K = jnp.broadcast_to(cam.K, d.shape + (3, 3))
  t = -jnp.einsum('...ij,...j->...i', R, centre)
  return Camera(K, R, t)


def kinect_v2_camera(distance_m: float = 3.5, height_m: float | None = None, lateral_m: float = 0.0,
                     bones: body.Bones = body.DEFAULT_BONES) -> Camera:
  """A realistic 1080p camera (Kinect V2 colour intrinsics) facing the subject.

  Args:
    distance_m: camera distance in front of the hip centre.
    height_m: camera height above the hip centre; default neck level.
    lateral_m: camera offset towards the subject's left (+y).
    bones: used for the default height.
  """
  height_m = bones.trunk if height_m is None else height_m
  K = intrinsics(KINECT_V2_FOCAL_PX, KINECT_V2_PRINCIPAL_POINT)
  R, t = extrinsics_facing_subject((distance_m, lateral_m, height_m))
  return Camera(jnp.asarray(K), jnp.asarray(R), jnp.asarray(t))
