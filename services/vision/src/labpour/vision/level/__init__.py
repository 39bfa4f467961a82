"""Reading the liquid level with the container's catalogue geometry and a known camera pose.

Where the vessel is named and the camera's pose relative to it is known, its wall can be projected
into the image exactly. :mod:`.strips` resamples the image along the projected inner wall, one row
per height of the container (the near wall and the far wall seen through it); :mod:`.model`'s small
CNN scores every height as the place of the liquid line; the fill height is that distribution's
mean, and the volume below it comes from the catalogue (``Container.interior_volume_ml``). The
spread of the distribution, calibrated on held-out renders, gives the interval.

:mod:`.data` renders the training set (compact, deterministic from its seeds), :mod:`.train` trains
and evaluates the model and exports it to ONNX, :mod:`.estimator` serves it.
"""
