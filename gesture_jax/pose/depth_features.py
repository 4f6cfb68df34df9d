"""Inputs of the depth estimators f_n, f_l, f_r and their pure forward pass (ch. 4.3).

    >>> x = estimator_features(body25, 'neck')        # [N, 97] upper_body_97
    >>> ok = estimable(body25, 'left')                # [N] Neck and LWrist detected
    >>> depth = apply_estimator(model, variables, inputs, target, 'left', body25)  # [N] m
    >>> pose, depth = augment_pose(key, pose, depth, scale=0.25, jitter_px=0.5)

f_n reads the 97-component upper-body vector (``features.upper_body_97``),
f_l and f_r that side's 54-component vector (``features.hand_54``). Every
feature is relative to the Neck, and a wrist's depth needs the wrist, so an
estimate is defined only where those joints are detected
(``REQUIRED_JOINTS``); elsewhere ``apply_estimator`` returns NaN, which
``focus.hand_box`` and ``focus.normalize_scale`` read as "depth unknown".
Training and inference share these functions.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.pose import features, skeleton

ESTIMATORS = ('neck', 'left', 'right')
FEATURE_DIM = {'neck': 97, 'left': 54, 'right': 54}
FEATURE_NAME = {'neck': 'upper_body_97', 'left': 'hand_54_left', 'right': 'hand_54_right'}
# BODY_25 / UPPER_8 joints an estimate is anchored on.
REQUIRED_JOINTS = {
    'neck': (skeleton.NECK,), 'left': (skeleton.NECK, skeleton.LWRIST),
    'right': (skeleton.NECK, skeleton.RWRIST)
}
SIDE_INDEX = {'left': 0, 'right': 1}  # In wrist_depth [.., 2] and hand_boxes [.., 2, 4].


def estimator_features(pose, name: str):
  """[..., D] augmented pose vector of estimator ``name`` from [..., 8|25, C] keypoints."""
  if name == 'neck':
    return features.upper_body_97(pose)
  if name in SIDE_INDEX:
    return features.hand_54(pose, name)
  raise ValueError(f'estimator must be one of {ESTIMATORS}, got {name!r}')


def estimable(pose, name: str):
  """bool [...]: the joints estimator ``name`` is anchored on are detected."""
  present = skeleton.present_mask(pose)
  return jnp.all(present[..., list(REQUIRED_JOINTS[name])], axis=-1)


def apply_estimator(model, variables, inputs, target, name: str, pose):
  """Depth [...] in metres from keypoints [..., 8|25, C] (NaN where not estimable).

  features -> standardize (``inputs``: a ``data.scalers.Standardizer``) ->
  MLP -> de-standardize (``target``: a ``TargetScaler``); pure and jit-able.
  """
  x = inputs.transform(estimator_features(pose, name))
  z, _ = model.apply(variables, x, train=False)
  depth = target.decode(z)
  return jnp.where(estimable(pose, name), depth, jnp.nan)


def mirror_pose(pose):
  """The horizontally mirrored UPPER_8 / BODY_25 pose: x -> -x, left and right swapped.

  The features are translation invariant, so no image width is needed;
  ``hand_54(mirror_pose(p), 'left') == hand_54(p, 'right') * MIRROR_SIGN_54``.
  """
  pose = np.asarray(pose)
  mirror = skeleton.UPPER_8_MIRROR if pose.shape[-2] == 8 else skeleton.BODY_25_MIRROR
  return skeleton.mirror_keypoints(pose, 1, mirror)


def augment_pose(key, pose, depth, scale: float, jitter_px: float):
  """Random apparent-size change and pixel jitter of a batch of poses.

  Scaling the 2D pose by s is what moving the person from depth d to d / s
  does to it (weak perspective), so the target becomes d / s. Each video of
  the training set is seen at one depth and nearly one scale; without this,
  the MLP can tell the depth from who and what it sees instead of from how
  big it is, and does not generalize to new subjects.

  Args:
    key: PRNG key.
    pose: [B, J, C] keypoints; missing joints stay (0, 0, 0).
    depth: [B] target depths.
    scale: s is log-uniform in [1 / (1 + scale), 1 + scale] (0: off).
    jitter_px: std of added Gaussian pixel noise (0: off).

  Returns:
    (pose [B, J, C], depth [B]).
  """
  k_scale, k_jitter = jax.random.split(key)
  present = skeleton.present_mask(pose)
  bound = math.log1p(scale)
  s = jnp.exp(jax.random.uniform(k_scale, depth.shape, minval=-bound, maxval=bound))
  xy = pose[..., :2] * s[:, None, None]
  if jitter_px:
    xy = xy + jitter_px * jax.random.normal(k_jitter, xy.shape)
  pose = jnp.where(present[..., None], jnp.concatenate([xy, pose[..., 2:]], axis=-1), 0.0)
  return pose, depth / s
