"""The built-in synthetic world (SPEC 2.1): data in the real on-disk formats, from a seed.

Two generators write what the real data sets would hold:

- `static_hands`: OpenSign-style RGB-D still frames of hand signs (.bin +
  OpenPose JSON), rendered by `render_static`.
- `upper_body`: IsoGD-style gesture videos (RGB and depth .avi, list files,
  OpenPose JSON, ground-truth .npz), from `motion`, rendered by
  `render_body`, with OpenPose-like `detections`.

Both draw the same people (`subjects`) with the same articulated hand
(`hand_model`) on the same drawing surfaces (`canvas`); `body_pose` turns
wrist paths into body-model angles, `seeding` gives every item its own
random stream, and `generation` claims output folders and runs the workers.
The formats live in `gesture_jax.data` (`opensign_io`, `isogd`), and so do
the background textures that training uses too (`backgrounds`).

    >>> from gesture_jax.data.synthetic import static_hands, upper_body
    >>> static_hands.generate_static_dataset('/tmp/opensign', subjects=5, frames_per_class=4)
    >>> upper_body.generate_dynamic_dataset('/tmp/isogd', subjects=5, classes=3)
"""
