"""Readers of the three dataset formats the models train on, and the writer of our own.

* :mod:`.lablv` — LabLiquidVolume sample folders (real captures and our synthetic renders).
* :mod:`.transproteus` — TransProteus (synthetic; EXR depth maps, content/vessel masks).
* :mod:`.labpics` — Vector-LabPics (real images; vessel and filled-material masks, no depth).
* :mod:`.level_renders` — our level renders, warped to the SDE's training camera as served images are.

Every reader yields :class:`Sample` objects with the same field names, so the training code
mixes datasets without knowing where a sample came from.
"""

from labpour.vision.data.sample import Sample

__all__ = ["Sample"]
