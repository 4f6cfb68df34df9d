"""TFDS dataset folder for ChaLearn LAP IsoGD (thesis ch. 4.2.1); the reader lives in the library.

The prepare step (videos -> OpenPose -> hand crops -> 40-step records) is
`gesture-jax prepare isogd` (`gesture_jax.data.dynamic_prepare`); this folder
documents the layout (README.md) and re-exports the reader:

    from gesture_jax.data import isogd_layout
    found = isogd_layout.read_samples('/data/isogd')                      # official split
    found = isogd_layout.read_samples('/data/isogd', 'thesis')   # the author's 35,930 / 6,000 / 6,000
    print(found.report.summary())

`dummy_data/` (written by make_dummy_data.py) is the released layout in
miniature.
"""

from gesture_jax.data.isogd import probe_video  # noqa: F401
from gesture_jax.data.isogd_layout import Samples, find_layout, read_samples  # noqa: F401
