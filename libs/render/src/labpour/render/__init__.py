"""Rendering of the catalogue's containers: the vision service trains on these images and the
gateway's camera serves them, so both see the same world.

Public API
----------
``render_container_view(container, volume_ml, *, seed, distance_m=None, width=640, height=480,
spp=8, method="pbr", liquid_color=None, elevation_deg=None, azimuth_deg=None, look_at=None, focal_px=None,
backdrop=None) -> RenderResult``
    One RGB view of a catalogue container (a name or a ``labpour.core.containers.Container``)
    holding ``volume_ml`` of liquid, seen from above by a RealSense-D415-like colour camera at
    ``distance_m`` (0.05–0.6 m, log-uniform from the seed when ``None``) from the opening. Everything
    not given (background, lighting, pose, liquid colour, glass or plastic look) is drawn from
    ``seed``, so one seed always gives the same image. ``method="pbr"`` path-traces with Mitsuba 3
    (``scalar_rgb``; dielectric glass/plastic and liquid, so refraction is physical);
    ``look_at`` (a point in the container's frame) aims the camera there instead of near the opening;
    ``focal_px`` replaces the D415's focal length at this size (a crop of a larger sensor: the same
    pixels per millimetre as the full image, fewer pixels to render).
    ``backdrop`` (``"grey"``, ``"white"`` or ``"checker"``, ``BACKDROPS``) puts a matte mat under the container
    and a panel at its far edge from the camera, as at a level camera (even, or a printed checkerboard); it
    draws nothing from the seed, so the rest of the scene (vessel, liquid, light, pose) is the seed's as
    without it.
    ``method="raster"`` is the cheap non-refractive compositor (first-hit shading of the same
    geometry) kept for comparison and previews.

``RenderResult``
    ``rgb`` (H×W×3 uint8), ``depth`` (H×W float32 metres, the sensor-like depth of the first
    opaque surface: table or background; transparent walls are invisible to it as they are to
    an active stereo camera), ``masks`` (dict ``vessel``/``liquid``/``opening`` → H×W bool),
    ``depths`` (dict ``vessel``/``liquid``/``opening`` → H×W float32 metres of that surface alone,
    0 outside its mask), ``intrinsics`` (fx, fy, cx, cy at the rendered size), ``camera_to_world``
    (4×4, Mitsuba's axes), ``container_to_world`` (4×4), ``camera_pose`` (a ``CameraPose``: the camera
    in the container's catalogue frame, OpenCV axes; ``CameraPose.project`` maps container points to
    pixels), and ``meta`` (volume, container, material, liquid colour, seed, spp, seconds).
    All depths are z-depths along the optical axis, like the D415's.

``render_microscope_image(confluence, *, seed, size=(480, 640)) -> MicroscopeImage``
    A synthetic bright-field image of adherent cells on a flask bottom with the requested
    confluence (fraction 0–1 of the area covered). ``image`` is H×W uint8 greyscale; ``mask`` is
    the cell-covered area; ``confluence`` is the exact covered fraction of the image; ``cell_count``
    the number of cells drawn.

``D415_INTRINSICS_640x480``
    The camera model (pixels at 640×480). Other sizes scale it.
"""

from __future__ import annotations

from labpour.render.camera import CameraPose, D415_INTRINSICS_640x480, Intrinsics
from labpour.render.microscope import MicroscopeImage, render_microscope_image
from labpour.render.scene import BACKDROPS, LIQUID_COLORS, RenderResult, render_container_view

__all__ = [
    "BACKDROPS",
    "LIQUID_COLORS",
    "CameraPose",
    "D415_INTRINSICS_640x480",
    "Intrinsics",
    "MicroscopeImage",
    "RenderResult",
    "render_container_view",
    "render_microscope_image",
]
