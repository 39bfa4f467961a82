"""The vision service's HTTP app: ``POST /estimate-volume`` and ``POST /analyze-cells``.

Both take ``multipart/form-data`` (file field ``image``; repeat it for a batch) or JSON with
base64 images (see :mod:`labpour.core.contracts.vision`). Inference runs in a worker thread,
one request at a time per model, so the event loop keeps answering ``/health``.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io
import json
import logging
import time
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any, TypeVar

import cv2
import numpy as np
from fastapi import APIRouter, FastAPI, Request
from PIL import Image
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from labpour.core.app import create_app as create_service_app
from labpour.core.app import problem_responses
from labpour.core.contracts.vision import (
    MAX_BATCH_IMAGES,
    MAX_IMAGE_BYTES,
    MAX_IMAGE_PIXELS,
    AnalyzeCellsRequest,
    AnalyzeCellsResponse,
    CameraIntrinsics,
    EstimateVolumeRequest,
    EstimateVolumeResponse,
    ImageVolume,
    VolumeTimings,
)
from labpour.core.problems import ProblemError
from labpour.vision import __version__
from labpour.vision.cells import analyse_cells
from labpour.vision.settings import VisionSettings
from labpour.vision.views import CombinedReading, ViewReading, combine_views

if TYPE_CHECKING:
    from labpour.core.containers import Container

SERVICE_NAME = "vision"
log = logging.getLogger("labpour.vision")
Image.MAX_IMAGE_PIXELS = None  # the size check below answers 413 before any decoding
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


# --------------------------------------------------------------------------- decoding


def decode_image(data: bytes, field: str) -> np.ndarray:
    """PNG/JPEG bytes → H×W×3 uint8 RGB, or a 413/415/422 problem naming ``field``."""
    if len(data) > MAX_IMAGE_BYTES:
        raise ProblemError(
            413,
            f"image is {len(data)} bytes; the limit is {MAX_IMAGE_BYTES} bytes (10 MB)",
            field=field,
            limit_bytes=MAX_IMAGE_BYTES,
        )
    if len(data) == 0:
        raise ProblemError(422, "image is empty", field=field)
    if not (data.startswith((_PNG_MAGIC, _JPEG_MAGIC))):
        raise ProblemError(415, "not a PNG or JPEG image", field=field, title="Unsupported Media Type")
    try:
        image = Image.open(io.BytesIO(data))
        width, height = image.size
    except Exception as exc:
        raise ProblemError(422, f"corrupt image header: {type(exc).__name__}", field=field) from exc
    if width * height > MAX_IMAGE_PIXELS:
        raise ProblemError(
            413,
            f"image is {width}×{height} = {width * height / 1e6:.1f} MP; the limit is 20 MP",
            field=field,
            limit_pixels=MAX_IMAGE_PIXELS,
        )
    try:
        image.load()
        rgb = np.asarray(image.convert("RGB"))
    except Exception as exc:  # truncated or corrupt data
        raise ProblemError(422, f"corrupt or truncated image: {exc}", field=field) from exc
    if rgb.ndim != 3 or min(rgb.shape[:2]) < 16:
        raise ProblemError(422, "image must be at least 16×16 pixels", field=field)
    return rgb


def decode_base64(text: str, field: str) -> bytes:
    if len(text) > MAX_IMAGE_BYTES * 4 // 3 + 8:
        raise ProblemError(
            413, f"image is over the limit of {MAX_IMAGE_BYTES} bytes (10 MB)", field=field, limit_bytes=MAX_IMAGE_BYTES
        )
    if text.startswith("data:") and "," in text:
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ProblemError(422, f"not valid base64: {exc}", field=field) from exc


def _png_b64(array: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", array)
    return base64.b64encode(buf.tobytes()).decode() if ok else ""


RequestModel = TypeVar("RequestModel", EstimateVolumeRequest, AnalyzeCellsRequest)

# Form fields that are not plain text: the intrinsics' four numbers, the poses as JSON, the flags.
_INTRINSICS_FIELDS = frozenset({"fx", "fy", "cx", "cy"})
_JSON_FIELDS = frozenset({"camera_pose", "camera_poses"})
_FLAG_FIELDS = frozenset({"return_masks", "return_depth", "return_mask"})


async def _read_request(request: Request, model: type[RequestModel]) -> tuple[RequestModel, list[bytes]]:
    """Parse JSON or multipart into (validated model, raw image bytes). One route takes both content types, which
    FastAPI's declared body parameters cannot (a route reads JSON or a form, not either): see docs/vision.md."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        return await _read_json(request, model)
    if content_type == "multipart/form-data":
        return await _read_multipart(request, model)
    raise ProblemError(
        415,
        f"Content-Type must be multipart/form-data or application/json, not {content_type or 'none'}",
        field="header.content-type",
        title="Unsupported Media Type",
    )


def _image_field(model: type[EstimateVolumeRequest | AnalyzeCellsRequest]) -> str:
    return "images_base64" if model is EstimateVolumeRequest else "image_base64"


async def _read_json(request: Request, model: type[RequestModel]) -> tuple[RequestModel, list[bytes]]:
    try:
        payload = json.loads(await request.body())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ProblemError(422, f"body is not valid JSON: {exc}", field="body") from exc
    if not isinstance(payload, dict):
        raise ProblemError(422, "body must be a JSON object", field="body")
    parsed = _validate(model, payload, strict=None)
    images: list[str] = parsed.images_base64 if isinstance(parsed, EstimateVolumeRequest) else [parsed.image_base64]
    field = f"body.{_image_field(model)}"
    return parsed, [decode_base64(text, f"{field}[{i}]") for i, text in enumerate(images)]


async def _read_multipart(request: Request, model: type[RequestModel]) -> tuple[RequestModel, list[bytes]]:
    try:
        form = await request.form(max_files=MAX_BATCH_IMAGES + 1, max_fields=32)
    except Exception as exc:
        raise ProblemError(422, f"malformed multipart body: {exc}", field="body") from exc
    files = [item for item in form.getlist("image") if isinstance(item, UploadFile)]
    if not files:
        raise ProblemError(422, "multipart field 'image' (a file) is required", field="body.image")
    if len(files) > MAX_BATCH_IMAGES:
        raise ProblemError(422, f"at most {MAX_BATCH_IMAGES} images per request", field="body.image")
    raw: list[bytes] = []
    for i, upload in enumerate(files):
        data = await upload.read(MAX_IMAGE_BYTES + 1)
        if len(data) > MAX_IMAGE_BYTES:
            raise ProblemError(
                413,
                f"image {i} is over the limit of {MAX_IMAGE_BYTES} bytes (10 MB)",
                field=f"body.image[{i}]",
                limit_bytes=MAX_IMAGE_BYTES,
            )
        raw.append(data)
    fields = {key: value for key, value in form.items() if key != "image" and isinstance(value, str)}
    return _form_model(model, fields, len(raw)), raw


def _form_model(model: type[RequestModel], fields: dict[str, str], n_images: int) -> RequestModel:
    """The request model from multipart text fields; the images travel as files beside them."""
    data: dict[str, object] = {}
    intrinsics: dict[str, str] = {}
    for key, value in fields.items():
        if key in _INTRINSICS_FIELDS:
            intrinsics[key] = value
            data["intrinsics"] = intrinsics
        elif key in _JSON_FIELDS:
            try:
                data[key] = json.loads(value)
            except json.JSONDecodeError as exc:
                raise ProblemError(422, f"{key} must be JSON (a 4×4 array of numbers): {exc}", field=f"body.{key}") from exc
        elif key in _FLAG_FIELDS:
            data[key] = value.strip().lower() in {"1", "true", "yes", "on"}
        elif value.strip() != "":
            data[key] = value
    # Placeholders for the images, which are checked as files.
    data[_image_field(model)] = [""] * n_images if model is EstimateVolumeRequest else ""
    return _validate(model, data, strict=False)  # form fields are text: "500" is a number here


def _validate(model: type[RequestModel], data: dict[str, object], strict: bool | None) -> RequestModel:
    """``model`` from ``data``, or a 422 naming the first invalid field."""
    try:
        return model.model_validate(data, strict=strict)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ProblemError(422, f"{loc}: {first['msg']}", field=f"body.{loc}") from exc


# --------------------------------------------------------------------------- routes


def _known_vessels() -> Mapping[str, Container]:
    from labpour.core.containers import CONTAINERS

    return CONTAINERS


def _json_or_form_body(model: type[RequestModel], form_fields: dict[str, Any]) -> dict[str, Any]:
    """The ``openapi_extra`` of a route that reads its body itself (``_read_request``): the JSON form is the
    model, the multipart form ``form_fields``, of which the file field ``image`` is required."""
    return {
        "requestBody": {
            "content": {
                "application/json": {"schema": model.model_json_schema()},
                "multipart/form-data": {"schema": {"type": "object", "required": ["image"], "properties": form_fields}},
            },
            "required": True,
        }
    }


def build_router() -> APIRouter:
    router = APIRouter(tags=["vision"])
    estimate_doc = _json_or_form_body(
        EstimateVolumeRequest,
        {
            "image": {"type": "array", "items": {"type": "string", "format": "binary"}},
            "vessel": {"type": "string"},
            "vessel_volume_ml": {"type": "number"},
            "fx": {"type": "number"},
            "fy": {"type": "number"},
            "cx": {"type": "number"},
            "cy": {"type": "number"},
            "camera_pose": {
                "type": "string",
                "description": "JSON 4×4 camera-to-vessel transform (see the JSON form)",
            },
            "camera_poses": {"type": "string", "description": "JSON list of 4×4 transforms, one per image"},
            "return_masks": {"type": "boolean"},
            "return_depth": {"type": "boolean"},
        },
    )

    @router.post(
        "/estimate-volume",
        response_model=EstimateVolumeResponse,
        openapi_extra=estimate_doc,
        summary="Liquid volume in a transparent vessel from one or more RGB images",
        responses=problem_responses(415),
    )
    async def estimate_volume(request: Request) -> EstimateVolumeResponse:
        started = time.perf_counter()
        body, raw_images = await _read_request(request, EstimateVolumeRequest)
        vessel_volume = body.vessel_volume_ml
        if body.vessel is not None:
            known = _known_vessels()
            if body.vessel not in known:
                raise ProblemError(
                    422,
                    f"unknown vessel {body.vessel!r}; known vessels: {', '.join(known)}",
                    field="body.vessel",
                    known_vessels=list(known),
                )
            if vessel_volume is None:
                from labpour.vision.generate import vessel_volume_ml

                vessel_volume = vessel_volume_ml(known[body.vessel])
        images: list[tuple[np.ndarray, float]] = []
        for i, data in enumerate(raw_images):
            t0 = time.perf_counter()
            rgb = decode_image(data, f"body.image[{i}]")
            images.append((rgb, (time.perf_counter() - t0) * 1000))
        estimator = request.app.state.estimator
        if estimator is None:
            raise ProblemError(503, f"models not loaded: {request.app.state.estimator_error}")
        intrinsics = body.intrinsics
        if intrinsics is not None:
            _check_intrinsics(intrinsics, images)
        intr = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy) if intrinsics else None
        calibration = request.app.state.camera_calibration
        if body.camera_pose is None and body.camera_poses is None and body.vessel is not None and calibration is not None:
            from labpour.vision.calibration import undistort

            try:
                undistorted = [undistort(rgb, calibration) for rgb, _ in images]
            except ValueError as exc:
                raise ProblemError(
                    422, f"{exc}; the calibration file is for {calibration.width}×{calibration.height} px", field="body.image"
                ) from exc
            images = [(image, decode_ms) for (image, _), (_, decode_ms) in zip(undistorted, images, strict=True)]
            pinhole = undistorted[0][1]
            intr = (pinhole.fx, pinhole.fy, pinhole.cx, pinhole.cy)
            body = body.model_copy(update={"camera_pose": calibration.camera_to_holder.tolist()})
        if body.camera_pose is not None or body.camera_poses is not None:
            return await _estimate_geometry(request, body, images, intr, started)
        keep = body.return_masks or body.return_depth
        async with request.app.state.inference_lock:
            estimates = [
                await run_in_threadpool(estimator.estimate, rgb, vessel_volume_ml=vessel_volume, intrinsics=intr, keep_maps=keep)
                for rgb, _ in images
            ]
        metrics = request.app.state.volume_counter
        missing = [(i, e) for i, e in enumerate(estimates) if not e.vessel_found]
        if missing:
            metrics.labels(outcome="no_vessel").inc()
            raise no_vessel_problem([(i, e.vessel_confidence, e.vessel_pixel_fraction) for i, e in missing])
        results: list[ImageVolume] = []
        for i, ((rgb, decode_ms), est) in enumerate(zip(images, estimates, strict=True)):
            results.append(
                ImageVolume(
                    index=i,
                    volume_ml=est.volume_ml,
                    interval_low_ml=est.interval_ml[0],
                    interval_high_ml=est.interval_ml[1],
                    vessel_found=est.vessel_found,
                    vessel_confidence=est.vessel_confidence,
                    vessel_pixel_fraction=est.vessel_pixel_fraction,
                    width=int(rgb.shape[1]),
                    height=int(rgb.shape[0]),
                    masks_png={k: _png_b64(v.astype(np.uint8) * 255) for k, v in est.masks.items()}
                    if body.return_masks
                    else None,
                    depth_png={k: _png_b64(np.clip(v * 1000, 0, 65535).astype(np.uint16)) for k, v in est.depths.items()}
                    if body.return_depth
                    else None,
                    timings=VolumeTimings(decode_ms=decode_ms, **est.timings_ms),
                )
            )
        metrics.labels(outcome="ok").inc()
        combined = _combined(results)
        return EstimateVolumeResponse(
            volume_ml=combined.volume_ml,
            interval_low_ml=combined.low_ml,
            interval_high_ml=combined.high_ml,
            low_confidence=combined.views_disagree,
            warnings=list(combined.warnings),
            vessel_found=True,
            vessel_confidence=float(min(r.vessel_confidence for r in results)),
            method="sde_lve",
            model_variant=estimates[0].variant,
            vessel=body.vessel,
            vessel_volume_ml=vessel_volume,
            model_version=estimator.version,
            backend="onnxruntime" if estimator.backend == "onnx" else "torch",
            images=results,
            total_ms=(time.perf_counter() - started) * 1000,
        )

    cells_doc = _json_or_form_body(
        AnalyzeCellsRequest,
        {
            "image": {"type": "string", "format": "binary"},
            "cell_size_px": {"type": "number"},
            "return_mask": {"type": "boolean"},
        },
    )

    @router.post(
        "/analyze-cells",
        response_model=AnalyzeCellsResponse,
        openapi_extra=cells_doc,
        summary="Confluence and cell count of a microscope image of a flask",
        responses=problem_responses(415),
    )
    async def analyze_cells(request: Request) -> AnalyzeCellsResponse:
        started = time.perf_counter()
        body, raw_images = await _read_request(request, AnalyzeCellsRequest)
        if len(raw_images) != 1:
            raise ProblemError(422, "exactly one image is required", field="body.image")
        rgb = decode_image(raw_images[0], "body.image")
        result = await run_in_threadpool(analyse_cells, rgb, cell_size_px=body.cell_size_px)
        return AnalyzeCellsResponse(
            confluence_pct=result.confluence * 100,
            cell_count=result.cell_count,
            mean_cell_area_px=result.mean_cell_area_px,
            width=int(rgb.shape[1]),
            height=int(rgb.shape[0]),
            mask_png=_png_b64(result.mask.astype(np.uint8) * 255) if body.return_mask else None,
            total_ms=(time.perf_counter() - started) * 1000,
        )

    return router


def no_vessel_problem(missing: list[tuple[int, float, float]]) -> ProblemError:
    """422 for the images (index, vessel confidence, vessel pixel fraction) in which no vessel was found."""
    index, confidence, fraction = missing[0]
    return ProblemError(
        422,
        f"no vessel found in image {index} (confidence {confidence:.2f}, {fraction * 100:.2f} % of the pixels)",
        field=f"body.image[{index}]",
        title="No Vessel Found",
        type="urn:labpour:problem:no-vessel",
        vessel_found=False,
        vessel_confidence=confidence,
        images=[{"index": i, "vessel_confidence": c, "vessel_pixel_fraction": f} for i, c, f in missing],
    )


async def _estimate_geometry(
    request: Request,
    body: EstimateVolumeRequest,
    images: list[tuple[np.ndarray, float]],
    intr: tuple[float, float, float, float] | None,
    started: float,
) -> EstimateVolumeResponse:
    """Method geometry: the named vessel's level read from each image with its camera pose (labpour.vision.level)."""
    from labpour.render.camera import CameraPose, D415_INTRINSICS_640x480, Intrinsics
    from labpour.vision.level.estimator import ViewProblem

    if body.camera_pose is not None and body.camera_poses is not None:
        raise ProblemError(
            422, "give camera_pose (one for all images) or camera_poses (one per image), not both", field="body.camera_poses"
        )
    if body.vessel is None:
        raise ProblemError(
            422,
            "vessel is required with a camera pose: the level is read with the vessel's catalogue geometry",
            field="body.vessel",
        )
    single = body.camera_pose
    poses = body.camera_poses or ([single] * len(images) if single is not None else [])
    if len(poses) != len(images):
        raise ProblemError(422, f"{len(poses)} camera poses for {len(images)} images", field="body.camera_poses")
    level = request.app.state.level_estimator
    estimator = request.app.state.estimator
    if level is None or estimator is None:
        raise ProblemError(503, f"level reader not loaded: {request.app.state.level_error}")
    container = _known_vessels()[body.vessel]
    field_name = "body.camera_pose" if body.camera_pose is not None else "body.camera_poses"
    results: list[ImageVolume] = []
    readings: list[ViewReading] = []
    async with request.app.state.inference_lock:
        for i, ((rgb, decode_ms), matrix) in enumerate(zip(images, poses, strict=True)):
            height, width = rgb.shape[:2]
            if intr is None:
                default = D415_INTRINSICS_640x480.scaled(width, height)
                intrinsics = Intrinsics(default.fx, default.fx, width / 2.0, height / 2.0, width, height)
            else:
                intrinsics = Intrinsics(*intr, width, height)
            seg = await run_in_threadpool(estimator.segment, rgb, intr)
            if not seg.found:
                raise no_vessel_problem([(i, seg.confidence, seg.fraction)])
            try:
                est = await run_in_threadpool(level.estimate, rgb, container, CameraPose(np.asarray(matrix)), intrinsics, seg)
            except ViewProblem as problem:
                field = (
                    problem.field
                    if problem.field != "body.camera_pose"
                    else (field_name if body.camera_pose is not None else f"body.camera_poses[{i}]")
                )
                request.app.state.volume_counter.labels(outcome=problem.kind).inc()
                raise ProblemError(
                    422,
                    f"image {i}: {problem}",
                    field=field,
                    title="Level Not Readable",
                    type=f"urn:labpour:problem:{problem.kind}",
                    image=i,
                    **problem.details,
                ) from problem
            timings = VolumeTimings(
                decode_ms=decode_ms,
                preprocess_ms=seg.timings_ms["preprocess_ms"],
                sde_ms=seg.timings_ms["sde_ms"],
                level_ms=est.timings_ms["total_ms"],
                total_ms=decode_ms + seg.timings_ms["preprocess_ms"] + seg.timings_ms["sde_ms"] + est.timings_ms["total_ms"],
            )
            readings.append(ViewReading(est.volume_ml, est.interval_ml[0], est.interval_ml[1], est.empty_or_full))
            results.append(
                ImageVolume(
                    index=i,
                    volume_ml=est.volume_ml,
                    interval_low_ml=est.interval_ml[0],
                    interval_high_ml=est.interval_ml[1],
                    vessel_found=True,
                    vessel_confidence=seg.confidence,
                    vessel_pixel_fraction=seg.fraction,
                    width=width,
                    height=height,
                    fill_height_mm=est.fill_height_m * 1000.0,
                    camera_elevation_deg=est.elevation_deg,
                    low_confidence=est.low_confidence,
                    warnings=est.warnings,
                    masks_png={
                        k: _png_b64(v.astype(np.uint8) * 255)
                        for k, v in zip(("vessel", "liquid", "opening"), seg.masks, strict=True)
                    }
                    if body.return_masks
                    else None,
                    timings=timings,
                )
            )
    request.app.state.volume_counter.labels(outcome="ok").inc()
    combined = combine_views(readings)
    return EstimateVolumeResponse(
        volume_ml=combined.volume_ml,
        interval_low_ml=combined.low_ml,
        interval_high_ml=combined.high_ml,
        vessel_found=True,
        vessel_confidence=float(min(r.vessel_confidence for r in results)),
        method="geometry",
        model_variant="level",
        low_confidence=combined.views_disagree or any(r.low_confidence for r in results),
        warnings=list(combined.warnings),
        vessel=body.vessel,
        vessel_volume_ml=body.vessel_volume_ml,
        model_version=level.version,
        backend="onnxruntime",
        images=results,
        total_ms=(time.perf_counter() - started) * 1000,
    )


def _combined(results: list[ImageVolume]) -> CombinedReading:
    return combine_views([ViewReading(r.volume_ml, r.interval_low_ml, r.interval_high_ml) for r in results])


def _check_intrinsics(intrinsics: CameraIntrinsics, images: list[tuple[np.ndarray, float]]) -> None:
    for i, (rgb, _) in enumerate(images):
        h, w = rgb.shape[:2]
        if intrinsics.cx > w or intrinsics.cy > h:
            raise ProblemError(
                422,
                f"principal point ({intrinsics.cx}, {intrinsics.cy}) lies outside image {i} ({w}×{h})",
                field="body.intrinsics",
            )


def create_app(settings: VisionSettings | None = None) -> FastAPI:
    settings = settings or VisionSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.inference_lock = asyncio.Lock()
        app.state.estimator, app.state.estimator_error = None, "not loaded yet"
        app.state.level_estimator, app.state.level_error = None, "not loaded yet"
        app.state.camera_calibration = None
        if settings.camera_calibration is not None:  # a bad file stops the start: the cell would read wrong volumes
            from labpour.vision.calibration import load_calibration

            app.state.camera_calibration = load_calibration(settings.camera_calibration)
        try:
            from labpour.vision.level.estimator import LevelEstimator

            app.state.level_estimator = await run_in_threadpool(LevelEstimator, settings.models_dir, settings.inference_threads)
        except Exception as exc:  # the SDE/LVE path still serves; requests with a camera pose get 503
            app.state.level_error = f"{type(exc).__name__}: {exc}"
            log.error("level reader not loaded", extra={"error": app.state.level_error})
        try:
            from labpour.vision.inference import VolumeEstimator

            app.state.estimator = await run_in_threadpool(
                VolumeEstimator, settings.models_dir, settings.backend, settings.inference_threads
            )
        except Exception as exc:  # the service still serves /analyze-cells and reports not ready
            app.state.estimator_error = f"{type(exc).__name__}: {exc}"
            log.error("volume models not loaded", extra={"error": app.state.estimator_error})
        yield

    def models_ready(app: FastAPI) -> str | None:
        if getattr(app.state, "estimator", None) is None:
            return f"volume models not loaded: {getattr(app.state, 'estimator_error', 'starting')}"
        if getattr(app.state, "level_estimator", None) is None:
            return f"level reader not loaded: {getattr(app.state, 'level_error', 'starting')}"
        return None

    app = create_service_app(
        name=SERVICE_NAME,
        version=__version__,
        settings=settings,
        description="vision service: liquid volume from one RGB image; cell confluence",
        routers=[build_router()],
        lifespan=lifespan,
        readiness=[models_ready],
    )
    app.state.volume_counter = app.state.metrics.counter(
        "vision_volume_estimates", "Volume estimation requests by outcome", ("outcome",)
    )
    return app
