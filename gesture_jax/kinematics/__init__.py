"""3D human pose from 2D keypoints (thesis ch. 5): body model, FK, camera, fit.

    >>> from gesture_jax.kinematics import fit
    >>> result = fit.fit_pose_3d(body25, mode='upper')   # [..., 25, 3] -> angles [..., 19]
    >>> result.joints3d                                   # [..., 14, 3] metres, body frame
    >>> clip = fit.fit_sequence(body25_clip, mode='full') # [T, 25, 3], warm-started

Modules: `body` (angle names, Table 5.1 limits, model keypoints, bone
lengths), `fk` (forward kinematics and its analytic Jacobian), `camera`
(pinhole projection, the virtual camera of ch. 5.3), `normalize` (the
ch. 5.4 position / scale normalization), `solvers` (Levenberg-Marquardt,
BFGS), and the fit in layers: `fastmath` (small-array math for the inner
loops), `modes` (which keypoints and angles a mode fits, the neutral pose,
limits), `objective` (residuals, Jacobian, one frame's solve), `starts`
(closed-form guesses and restarts), `fit` (fit_pose_3d, fit_sequence,
fit_batch, evaluate_pose).
"""
