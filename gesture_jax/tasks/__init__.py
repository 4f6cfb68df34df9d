"""One pipeline per task, each reading top to bottom: readers -> Task -> train -> evaluate.

- ``static_gestures``: hand crops -> Inception V3 / SmallCNN (thesis ch. 3).
- ``depth_estimators``: 2D pose -> neck and wrist depth, f_n, f_l, f_r (ch. 4.3).

Task modules import the library (``models``, ``pose``, ``data``, ``train``);
nothing in the library imports them, and inference never does.
"""
