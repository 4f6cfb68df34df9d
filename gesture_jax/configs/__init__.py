"""Built-in experiment configs that ship with the package (the synthetic demos).

    gesture-jax train --config static_synthetic:quick --workdir runs/static ...
    gesture-jax train-depth --config depth_estimators:quick --workdir runs/depth

A bare name in ``--config`` resolves here; a path (``experiments/x.py:arg``)
loads that file. Copy one of these files to start an experiment of your own.
"""
