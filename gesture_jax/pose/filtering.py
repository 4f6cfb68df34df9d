"""Skeleton filtering: missing-joint replacement, then Gaussian smoothing.

Thesis ch. 4.3.1, eqs. 4.1-4.2 and Fig. 4.2 (SPEC 4). OpenPose has no
tracking: joints drop out for a frame or two and jitter. Each joint keeps a
window of the last K frames (K odd, default 7) and a replacement counter i.
For every new frame, per joint:

  (a) new value missing, previous present, i < K: copy the previous value
      (with its confidence) into the new slot, i += 1;
  (b) new value missing, previous present, i == K (K copies in a row
      already): zero the joint in the whole window, i = 0;
  (c) new value present, previous missing: write it into the whole window;
  a present value always resets i = 0, and so does a missing value after a
  missing one (the window just stays zero).

The filtered output is the Gaussian-smoothed (sigma 1, weights normalized to
sum 1) centre frame of the window, so the streaming form lags (K - 1) / 2
frames behind its input.

Missing joints in the smoothing. The rules keep every joint's window either
entirely present or entirely zero: (c) fills all of it, (a) only ever copies
a present value, (b) clears all of it. Smoothing therefore never mixes
coordinates with zeros: a joint whose window is present gets the plain
weighted mean (all K weights), one whose window is zero outputs (0, 0, 0),
i.e. stays missing. All C channels (x, y and the confidence) are smoothed
alike.

Missing input. A joint is missing when (x, y) = (0, 0), when any of its values
is NaN/inf, or when its confidence is negative (``skeleton.present_mask``);
missing joints are treated as OpenPose's (0, 0, 0), so NaN never reaches the
output.

Offline form. ``filter_sequence(x)[t]`` is what the streaming filter emits
for frame t, i.e. its output at step ``t + (K - 1) / 2``. The sequence start
needs no special case: the first present value fills the window (rule c),
which replicates it backwards. At the sequence end the last window entry is
replicated (as if the video were extended by frames that repeat it without
counting as replacements), which ``flush_filter`` reproduces for the
streaming form. A video shorter than the window needs no special case
either (it is filled and flushed like any other: T = 1 gives back its
frame); an empty one (T = 0) gives an empty output ``[..., 0, J, C]``. The
first (K - 1) / 2 outputs of the streaming form are a pre-roll (frames
before the start: the back-filled first present value, or zeros).

The offline form runs the streaming step under one ``lax.scan`` over time,
vectorized over every joint of every video at once (joints are independent,
so a batch of videos is just more joints). The recursion over time is
inherently sequential; everything inside a step is elementwise over
[K, videos x joints, C]. (A gather-free closed form of the counter
recursion with cumulative maxima was tried and was slower on CPU: XLA
re-fuses its K-term output into every consumer.)

Example::

    from gesture_jax.pose import filtering

    smooth = filtering.filter_sequence(pose)            # [T, 25, 3] -> [T, 25, 3]
    hands = filtering.filter_sequence(hand_right)       # [T, 21, 3] too

    step = jax.jit(filtering.filter_step)
    state = filtering.init_filter(25)                   # streaming, K = 7
    for frame in frames:                                # frame: [25, 3]
      state, out = step(state, frame)                   # out: frame t - 3
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.pose import skeleton

# ch. 4.3.1: "adjustable size K of odd numbers (selected value is 7)".
DEFAULT_WINDOW = 7
# SPEC 4: Gaussian smoothing with sigma 1 (in frames).
DEFAULT_SIGMA = 1.0


class FilterState(NamedTuple):
  """Streaming filter state (a pytree).

  Attributes:
    window: [K, J, C] the last K (replaced) frames, oldest first.
    counter: int32 [J] consecutive copies made for each joint (i in eq. 4.1).
  """
  window: jax.Array
  counter: jax.Array


def _check_window(window: int) -> int:
  if int(window) != window or window < 1 or window % 2 == 0:
    raise ValueError(f'filter window must be a positive odd int, got {window!r}')
  return int(window)


def _check_sigma(sigma):
  if isinstance(sigma, (int, float)) and not sigma > 0:
    raise ValueError(f'filter sigma must be > 0, got {sigma!r}')


def gaussian_weights(window: int = DEFAULT_WINDOW, sigma=DEFAULT_SIGMA):
  """Smoothing weights ``[K]``: exp(-(k - (K-1)/2)^2 / (2 sigma^2)), summing to 1."""
  window = _check_window(window)
  _check_sigma(sigma)
  offsets = jnp.arange(window, dtype=jnp.float32) - (window - 1) / 2
  w = jnp.exp(-0.5 * jnp.square(offsets / sigma))
  return w / jnp.sum(w)


def init_filter(num_joints: int, window: int = DEFAULT_WINDOW, channels: int = 3,
                dtype=jnp.float32) -> FilterState:
  """Empty streaming state: every joint missing, counters 0.

  Args:
    num_joints: J (25 for BODY_25, 21 for a hand, 8 for UPPER_8, ...).
    window: K, odd.
    channels: C (3 for (x, y, confidence), 2 for (x, y)).

  Returns:
    FilterState with window [K, J, C] zeros and counter [J] zeros.
  """
  window = _check_window(window)
  if num_joints < 1 or channels < 2:
    raise ValueError(f'need num_joints >= 1 and channels >= 2, got {num_joints}, {channels}')
  return FilterState(window=jnp.zeros((window, num_joints, channels), dtype), counter=jnp.zeros(
      (num_joints,), jnp.int32))


def _smooth_centre(window, sigma):
  w = gaussian_weights(window.shape[0], sigma).astype(window.dtype)
  # K explicit terms (an elementwise fusion; a K-long dot is slow on CPU).
  out = w[0] * window[0]
  for k in range(1, window.shape[0]):
    out = out + w[k] * window[k]
  return out


def filter_step(state: FilterState, frame, sigma=DEFAULT_SIGMA):
  """One streaming step: push a new frame, emit the filtered centre frame.

  Args:
    state: from ``init_filter`` or a previous step.
    frame: [J, C] new raw keypoints (missing: (0, 0, ...), NaN/inf or a
      negative confidence).
    sigma: Gaussian sigma in frames.

  Returns:
    (new_state, out): out is [J, C], the filtered frame (K - 1) / 2 steps
    before ``frame``. Pure; jit/vmap-able (jit it once and reuse it).
  """
  window, counter = state
  k = window.shape[0]
  frame = jnp.asarray(frame, window.dtype)
  if frame.shape != window.shape[1:]:
    raise ValueError(f'filter_step: frame must be {window.shape[1:]}, got {frame.shape}')
  present = skeleton.present_mask(frame)  # [J]
  frame = jnp.where(present[:, None], frame, 0)
  previous = window[-1]
  previous_present = jnp.any(previous[:, :2] != 0, axis=-1)  # window all-or-nothing
  copy = ~present & previous_present & (counter < k)  # rule (a)
  clear = ~present & previous_present & (counter >= k)  # rule (b)
  fill = present & ~previous_present  # rule (c)
  new = jnp.where(copy[:, None], previous, frame)  # zero when missing
  shifted = jnp.concatenate([window[1:], new[None]], axis=0)
  window = jnp.where(fill[None, :, None], frame[None], shifted)
  window = jnp.where(clear[None, :, None], 0, window)
  counter = jnp.where(copy, counter + 1, 0).astype(jnp.int32)
  return FilterState(window, counter), _smooth_centre(window, sigma)


def flush_filter(state: FilterState, sigma=DEFAULT_SIGMA):
  """The (K - 1) / 2 outputs still in the window at the end of a stream.

  The last window entry is replicated (no counter change, no rule b), which
  is the offline form's end-of-sequence rule: streaming outputs followed by
  ``flush_filter`` equal ``filter_sequence`` on the whole video.

  Returns:
    [(K - 1) / 2, J, C].
  """
  window = state.window
  half = (window.shape[0] - 1) // 2
  outs = []
  for _ in range(half):
    window = jnp.concatenate([window[1:], window[-1:]], axis=0)
    outs.append(_smooth_centre(window, sigma))
  if not outs:
    return jnp.zeros((0,) + window.shape[1:], window.dtype)
  return jnp.stack(outs)


def filter_sequence(x, window: int = DEFAULT_WINDOW, sigma: float = DEFAULT_SIGMA):
  """Offline filter over whole sequences (same numbers as the streaming form).

  Args:
    x: [..., T, J, C] raw keypoints, e.g. [T, 25, 3] body or [T, 21, 3] hand,
      with any leading batch axes (videos).
    window: K, odd (static).
    sigma: Gaussian sigma in frames.

  Returns:
    [..., T, J, C] float: frame t is the smoothed centre of the window that
    the streaming filter holds after frame t + (K - 1) / 2 (edges replicated,
    see the module docstring). T = 0 gives an empty [..., 0, J, C] array.
    jit-able (window static) and vmap-able.
  """
  x, window = _checked_input(x, window, sigma, 'filter_sequence')
  if x.size == 0:  # no frames (or no videos): nothing to filter
    return jnp.zeros(x.shape, x.dtype)
  return _filter_sequence(x, sigma, window)


def _checked_input(x, window, sigma, who: str):
  """(x as a float array [..., T, J, C >= 2], the checked window) or ValueError."""
  window = _check_window(window)
  _check_sigma(sigma)
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.float32)
  if x.ndim < 3 or x.shape[-1] < 2:
    raise ValueError(f'{who}: x must be [..., T, J, C>=2], got {x.shape}')
  return x, window


def _to_stream(x):
  """[..., T, J, C] -> [T, videos x joints, C]: every joint of every video is one stream."""
  t_len, channels = x.shape[-3], x.shape[-1]
  return jnp.moveaxis(x.reshape((-1,) + x.shape[-3:]), 1, 0).reshape(t_len, -1, channels)


def _from_stream(out, shape):
  """`_to_stream`'s inverse: [T, videos x joints, C] -> `shape` [..., T, J, C]."""
  t_len, joints, channels = shape[-3:]
  return jnp.moveaxis(out.reshape(t_len, -1, joints, channels), 0, 1).reshape(shape)


@functools.partial(jax.jit, static_argnums=2)
def _filter_sequence(x, sigma, window):
  # Joints are independent, so all videos' joints form one [T, M, C] stream
  # (time-major: each scan step reads one contiguous slab) and one lax.scan
  # of filter_step runs them together.
  stream = _to_stream(x)
  state = init_filter(stream.shape[1], window, x.shape[-1], x.dtype)
  state, emitted = jax.lax.scan(lambda st, frame: filter_step(st, frame, sigma), state, stream)
  # Step s emits frame s - half: drop the pre-roll, append the flushed tail.
  half = (window - 1) // 2
  out = jnp.concatenate([emitted, flush_filter(state, sigma)])[half:]
  return _from_stream(out, x.shape)


def filter_padded(x, lengths, window: int = DEFAULT_WINDOW, sigma: float = DEFAULT_SIGMA):
  """``filter_sequence`` of videos padded past their lengths, in one program per shape.

  For a batch of videos of different lengths, ``filter_sequence`` needs one
  call, and one compiled program, per length. Here every video is padded to
  a common T_pad (e.g. a ``batching.bucket_size``) and its true length is
  data: from step ``lengths[v]`` on, video v's streaming state takes the
  flush step (its last window entry replicated, no counter change) instead
  of the next frame, which is exactly ``flush_filter``'s end-of-sequence rule.

  Args:
    x: [..., T_pad, J, C] raw keypoints; frames at or past a video's length
      are ignored (any values).
    lengths: int, or int [...] (one per video): the true lengths, each in
      0..T_pad.
    window: K, odd (static).
    sigma: Gaussian sigma in frames.

  Returns:
    [..., T_pad, J, C] float: rows t < lengths equal
    ``filter_sequence(x[..., :length, :, :])``; rows past a length are 0.
    jit-able (window static).
  """
  x, window = _checked_input(x, window, sigma, 'filter_padded')
  if not isinstance(lengths, jax.core.Tracer):
    t_pad = x.shape[-3]
    bad = np.asarray(lengths)
    if np.any((bad < 0) | (bad > t_pad)):
      raise ValueError(f'filter_padded: lengths must lie in 0..{t_pad} (the padded length), '
                       f'got {bad.min()}..{bad.max()}')
  lengths = jnp.broadcast_to(jnp.asarray(lengths, jnp.int32), x.shape[:-3])
  if x.size == 0:
    return jnp.zeros(x.shape, x.dtype)
  return _filter_padded(x, lengths, sigma, window)


@functools.partial(jax.jit, static_argnums=3)
def _filter_padded(x, lengths, sigma, window):
  # As _filter_sequence: every joint of every video is one stream, with its
  # video's length. The scan runs `half` steps past T_pad so that a video as
  # long as T_pad flushes inside it too.
  t_pad, joints = x.shape[-3], x.shape[-2]
  half = (window - 1) // 2
  stream = _to_stream(x)
  stream = jnp.concatenate([stream, jnp.zeros((half,) + stream.shape[1:], stream.dtype)])
  live_until = jnp.repeat(lengths.reshape(-1), joints)  # [videos x joints]

  def step(state, inputs):
    frame, k = inputs
    pushed, out = filter_step(state, frame, sigma)
    flushed = jnp.concatenate([state.window[1:], state.window[-1:]], axis=0)
    live = k < live_until
    window_ = jnp.where(live[None, :, None], pushed.window, flushed)
    counter = jnp.where(live, pushed.counter, state.counter)
    out = jnp.where(live[:, None], out, _smooth_centre(flushed, sigma))
    return FilterState(window_, counter), out

  state = init_filter(stream.shape[1], window, x.shape[-1], x.dtype)
  _, emitted = jax.lax.scan(step, state, (stream, jnp.arange(t_pad + half)))
  out = emitted[half:]  # Step s emits frame s - half.
  out = jnp.where((jnp.arange(t_pad)[:, None] < live_until[None])[..., None], out, 0)
  return _from_stream(out, x.shape)
