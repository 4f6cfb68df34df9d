"""Host-side checks of what robot code passes to the predictors, before any jitted call.

    >>> crops = image_batch(crops, 'images')           # uint8 or float32 [N, H, W, 3]
    >>> frames = image_batch(frames, 'rgb', integer=True)   # uint8 [N, H, W, 3]
    >>> pose = keypoint_batch(pose)                    # float32 [N, 25, 3], missing = 0
    >>> depth = depth_batch(depth, frames.shape)       # float32 [N, H, W] metres

Every check raises a one-line ``TypeError`` / ``ValueError`` naming the
argument and the problem, so a wrong input never reaches the model (where it
would fail with a shape error from inside XLA or, worse, give a silently
wrong label). The accepted inputs:

- images (crops and frames): a numpy or jax array ``[N, H, W, 3]`` RGB (a
  Python list is a TypeError: convert it with ``np.asarray`` yourself, so
  that a ragged list of crops of different sizes fails where it is made).
  uint8 as it comes from a camera; any other integer dtype whose values lie
  in [0, 255]; or float whose values are finite and lie in [0, 255]. Float
  images whose values all lie in [0, 1] (and are not all 0) are rejected:
  they look like normalized images, which would all read as black. Crops
  keep uint8 as uint8 and become float32 otherwise; frames become uint8
  (float frames are rounded: they are camera images).
- keypoints: a numpy or jax array ``[N, 25 | 8, 2 | 3]`` BODY_25 or UPPER_8,
  (x, y[, confidence]) pixels. A missing joint is OpenPose's (0, 0, 0), NaN /
  inf, or a negative confidence (``skeleton.present_mask``): missing joints
  become (0, 0, 0), UPPER_8 is padded to BODY_25 with missing joints, and
  (x, y)-only input gets confidence 1 for every present joint.
- depth maps: float ``[N, H, W]`` in metres, the frames' N, H, W; values
  <= 0, NaN and inf mean "no measurement" and are allowed. Integer maps
  (millimetres, as sensors write them) are rejected, and so are float maps
  whose valid values have a median above ``MAX_MEDIAN_DEPTH_M``.
"""

from __future__ import annotations

import jax
import numpy as np

from gesture_jax.pose import skeleton

# A depth map whose valid values have a median beyond this is not in metres
# (Kinect v2 measures up to 4.5 m; millimetre maps have medians of ~1000).
MAX_MEDIAN_DEPTH_M = 20.0
ARRAY_TYPES = (np.ndarray, jax.Array)


def _array(x, what: str, shape: str) -> np.ndarray:
  if not isinstance(x, ARRAY_TYPES):
    raise TypeError(f'{what} must be a numpy or jax array {shape}, got {type(x).__name__} '
                    '(convert it with np.asarray)')
  return np.asarray(x)


def image_batch(images, what: str = 'images', integer: bool = False) -> np.ndarray:
  """Checked RGB images: uint8 [N, H, W, 3], or float32 [N, H, W, 3] in [0, 255].

  Args:
    images: numpy or jax array [N, H, W, 3], uint8, integer in [0, 255] or
      float in [0, 255] (see the module docstring).
    what: the argument's name, for messages.
    integer: return uint8 whatever the input dtype (frames); else float
      input stays float (as float32).

  Returns:
    uint8 or float32 [N, H, W, 3] numpy array.
  """
  x = _array(images, what, '[N, H, W, 3]')
  if x.ndim != 4 or x.shape[-1] != 3:
    raise ValueError(f'{what} must be RGB images [N, H, W, 3], got shape {x.shape}')
  if x.shape[1] == 0 or x.shape[2] == 0:
    raise ValueError(f'{what}: images of size {x.shape[1]}x{x.shape[2]} are empty')
  if x.dtype == np.uint8:
    return x
  if x.dtype == np.bool_ or not (np.issubdtype(x.dtype, np.integer) or
                                 np.issubdtype(x.dtype, np.floating)):
    raise TypeError(f'{what} must be uint8, integer or float, got dtype {x.dtype}')
  if x.size == 0:
    return x.astype(np.uint8 if integer or np.issubdtype(x.dtype, np.integer) else np.float32)
  if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
    raise ValueError(f'{what} contain NaN or inf values')
  lo, hi = float(x.min()), float(x.max())
  if lo < 0 or hi > 255:
    raise ValueError(f'{what}: values must lie in [0, 255] (uint8 scale), got [{lo:g}, {hi:g}]')
  if np.issubdtype(x.dtype, np.integer):
    return x.astype(np.uint8)
  if 0 < hi <= 1.0:
    raise ValueError(f'{what}: values look like [0, 1] (max {hi:g}); pass uint8 or [0, 255]')
  return np.rint(x).astype(np.uint8) if integer else x.astype(np.float32)


def keypoint_batch(keypoints, what: str = 'keypoints') -> np.ndarray:
  """Checked keypoints as float32 [N, 25, 3] BODY_25, missing joints (0, 0, 0).

  Args:
    keypoints: numpy or jax array [N, 25 | 8, 2 | 3] (x, y[, confidence]).

  Returns:
    float32 [N, 25, 3]: UPPER_8 padded with missing joints, (x, y)-only input
    with confidence 1 for present joints.
  """
  x = _array(keypoints, what, '[N, 25 | 8, 2 | 3]')
  if x.ndim != 3 or x.shape[1] not in (8, skeleton.NUM_BODY_25) or x.shape[2] not in (2, 3):
    raise ValueError(f'{what} must be [N, 25 | 8, 2 | 3] (BODY_25 or UPPER_8; x, y[, '
                     f'confidence]), got shape {x.shape}')
  if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
    raise TypeError(f'{what} must be float or integer pixels, got dtype {x.dtype}')
  x = x.astype(np.float32)
  present = skeleton.present_mask(x)
  if x.shape[2] == 2:
    x = np.concatenate([x, np.ones_like(x[..., :1])], axis=-1)
  x = np.where(present[..., None], x, 0.0).astype(np.float32)
  if x.shape[1] == 8:
    pad = np.zeros((len(x), skeleton.NUM_BODY_25 - 8, 3), np.float32)
    x = np.concatenate([x, pad], axis=1)  # UPPER_8 = BODY_25 indices 0..7.
  return x


def depth_batch(depth, frame_shape: tuple[int, ...], what: str = 'depth') -> np.ndarray:
  """Checked depth maps: float32 [N, H, W] metres (invalid <= 0 / NaN / inf kept).

  Args:
    depth: numpy or jax float array [N, H, W].
    frame_shape: the frames' shape [N, H, W, 3]; N, H, W must match.

  Returns:
    float32 [N, H, W].
  """
  x = _array(depth, what, '[N, H, W]')
  if not np.issubdtype(x.dtype, np.floating):
    raise TypeError(f'{what} must be float metres [N, H, W], got dtype {x.dtype} '
                    '(millimetres? divide by 1000)')
  if x.shape != tuple(frame_shape[:3]):
    raise ValueError(f'{what} must be [N, H, W] = {tuple(frame_shape[:3])} like the rgb '
                     f'frames, got shape {x.shape}')
  sample = x[:, ::8, ::8]
  valid = sample[np.isfinite(sample) & (sample > 0)]
  if valid.size and float(np.median(valid)) > MAX_MEDIAN_DEPTH_M:
    raise ValueError(f'{what}: median depth {float(np.median(valid)):g} does not look like '
                     'metres (millimetres? divide by 1000)')
  return x.astype(np.float32)


def check_batch_sizes(what: str, *arrays) -> int:
  """The common N of ``arrays`` (their first axes); one-line error when they differ."""
  sizes = [len(a) for a in arrays]
  if len(set(sizes)) > 1:
    raise ValueError(f'{what}: inputs have different batch sizes {sizes}')
  return sizes[0]
