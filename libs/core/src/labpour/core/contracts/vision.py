"""Vision service contracts: ``POST /estimate-volume`` and ``POST /analyze-cells``.

Both endpoints take either ``multipart/form-data`` (file field ``image``, repeated for a batch of
images; the other fields below as form fields) or ``application/json`` with base64 images.
Errors are problem+json: 413 (image over 10 MB or 20 MP, body too large), 415 (not an image),
422 (corrupt or truncated image, unknown vessel — the body lists the known names —, no vessel
found — the body gives the confidence —, invalid field).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from labpour.core.contracts.common import WireModel, WireRequest
from labpour.core.transforms import rigid_transform_problem

MAX_IMAGE_BYTES = 10 * 1024 * 1024
MAX_IMAGE_PIXELS = 20_000_000
MAX_BATCH_IMAGES = 4


class CameraIntrinsics(WireRequest):
    """Pinhole intrinsics of the image as sent (pixels). Omitted: the cell's D415 at the image's size."""

    fx: float = Field(gt=0, le=100_000)
    fy: float = Field(gt=0, le=100_000)
    cx: float = Field(ge=0, le=100_000)
    cy: float = Field(ge=0, le=100_000)


def _rigid(matrix: list[list[float]]) -> list[list[float]]:
    problem = rigid_transform_problem(matrix)
    if problem:
        raise ValueError(problem)
    return matrix


CameraToContainer = Annotated[
    list[Annotated[list[float], Field(min_length=4, max_length=4)]],
    Field(
        min_length=4,
        max_length=4,
        description=(
            "The camera's pose relative to the vessel: the 4×4 rigid transform (row-major, metres) taking points from the "
            "camera frame (OpenCV axes: x right, y down, z along the optical axis) to the vessel's catalogue frame "
            "(labpour.core.containers: z up the vessel's axis, origin at its inner bottom's level)."
        ),
    ),
    AfterValidator(_rigid),
]


class EstimateVolumeRequest(WireRequest):
    """JSON form of the request. ``images_base64`` holds one or more PNG/JPEG images."""

    images_base64: list[str] = Field(
        min_length=1, max_length=MAX_BATCH_IMAGES, description="Base64-encoded PNG or JPEG images (one per camera view)."
    )
    vessel: str | None = Field(
        None, description="Catalogue name of the vessel; selects the vessel-volume model.", examples=["Gibco_500mL"]
    )
    vessel_volume_ml: float | None = Field(None, gt=0, le=10_000, description="Vessel (brim) volume; overrides the catalogue's.")
    intrinsics: CameraIntrinsics | None = None
    camera_pose: CameraToContainer | None = Field(
        None,
        description="With `vessel`: the level is read with the catalogue geometry from this pose (method "
        "`geometry`) in every image; the gateway's `GET /camera` sends it as `X-Camera-Pose`.",
    )
    camera_poses: list[CameraToContainer] | None = Field(
        None,
        min_length=1,
        max_length=MAX_BATCH_IMAGES,
        description="One camera pose per image, in the images' order (views from different sides); instead of `camera_pose`.",
    )
    return_masks: bool = Field(False, description="Include the vessel/liquid/opening masks as PNG (base64).")
    return_depth: bool = Field(False, description="Include the segmented depth maps as 16-bit PNG in mm (base64).")


class VolumeTimings(WireModel):
    decode_ms: float
    preprocess_ms: float
    sde_ms: float
    lve_ms: float = Field(default=0.0, description="The LVE regression (method sde_lve).")
    level_ms: float = Field(default=0.0, description="The view checks, wall strip and level reader (method geometry).")
    total_ms: float


class ImageVolume(WireModel):
    index: int = Field(description="Position of the image in the request.")
    volume_ml: float
    interval_low_ml: float
    interval_high_ml: float
    vessel_found: bool
    vessel_confidence: float = Field(ge=0, le=1, description="Mean vessel probability over the vessel mask.")
    vessel_pixel_fraction: float
    width: int
    height: int
    fill_height_mm: float | None = Field(
        default=None, description="Method geometry: the liquid's surface above the vessel's inner bottom."
    )
    camera_elevation_deg: float | None = Field(
        default=None, description="Method geometry: the camera above the horizontal, seen from the vessel."
    )
    low_confidence: bool = Field(default=False, description="The reading is flagged: see `warnings`.")
    warnings: list[str] = Field(default_factory=list)
    masks_png: dict[str, str] | None = Field(default=None, description="name → base64 PNG (0/255), at the model's input size.")
    depth_png: dict[str, str] | None = Field(default=None, description="name → base64 16-bit PNG of depth in mm.")
    timings: VolumeTimings


class EstimateVolumeResponse(WireModel):
    volume_ml: float = Field(
        description="The images' estimates together: the mean of one or two (the paper averaged two views), the median "
        "of three or more."
    )
    interval_low_ml: float
    interval_high_ml: float
    interval_confidence: float = Field(default=0.9, description="Nominal coverage of the interval (held-out calibration).")
    vessel_found: bool
    vessel_confidence: float
    method: Literal["geometry", "sde_lve"] = Field(
        default="sde_lve",
        description="geometry: the liquid line read along the catalogue vessel's wall projected from "
        "`camera_pose`; sde_lve: the paper's two-step CNN (segmentation and depth, then regression).",
    )
    model_variant: Literal["level", "depth", "depth_volume"] = Field(
        description="level: the geometry method's level reader; depth: segmented depth maps only; depth_volume: plus "
        "the vessel volume."
    )
    low_confidence: bool = Field(
        default=False,
        description="Some image's reading is flagged (see the images' `warnings`), or the views disagree (`warnings`): "
        "do not trust it without a second source.",
    )
    warnings: list[str] = Field(
        default_factory=list,
        description="About the views together: `views-disagree` when two views' intervals do not overlap, or fewer "
        "than half of three or more hold their median (the interval then spans them all); `views-outlying` names "
        "the views left out of the interval because theirs does not hold the median; `views-empty-or-full` names "
        "the views left out because their wall shows no liquid line while another view's does.",
    )
    vessel: str | None = None
    vessel_volume_ml: float | None = None
    model_version: str
    backend: str = Field(description="onnxruntime or torch")
    images: list[ImageVolume]
    total_ms: float


class AnalyzeCellsRequest(WireRequest):
    image_base64: str = Field(description="Base64-encoded PNG or JPEG microscope image.")
    cell_size_px: float = Field(46.0, gt=2, le=2000, description="Typical cell length in pixels at this magnification.")
    return_mask: bool = False


class AnalyzeCellsResponse(WireModel):
    confluence_pct: float = Field(ge=0, le=100, description="Share of the image covered by cells.")
    cell_count: int = Field(ge=0, description="Estimated number of cells in the image.")
    mean_cell_area_px: float | None = None
    width: int
    height: int
    mask_png: str | None = None
    method: str = "opencv-texture-otsu"
    total_ms: float
