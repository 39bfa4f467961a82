"""One camera view of a catalogue container holding liquid (see the package docstring)."""

from __future__ import annotations

import math
import multiprocessing.util
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labpour.render.camera import CameraPose, D415_INTRINSICS_640x480, Intrinsics

# Colours of cell-culture media as a transmittance tint per unit path (RGB).
LIQUID_COLORS: dict[str, tuple[float, float, float]] = {
    "phenol_red": (0.95, 0.45, 0.58),
    "clear": (0.98, 0.98, 0.98),
    "pale_yellow": (0.97, 0.90, 0.55),
}
DISTANCE_RANGE_M = (0.05, 0.6)
# Mitsuba starts camera rays on the near plane, so a depth AOV measures from there; _depth_of adds it back.
NEAR_CLIP_M = 0.005
MASK_NAMES = ("vessel", "liquid", "opening")
METHODS = ("pbr", "raster")
# A mounted level camera sees the container against an even field, as level inspection does: a matte mat on the
# bench around the holder and a panel standing at its far edge. Looking down at the wall, the line of sight
# through the far wall ends on the mat, so the liquid line is seen against it, not against the clutter behind.
# The reflectance of a backdrop's dark and light squares; equal for an even one. grey: a mid-grey mat, which a
# bright lamp does not burn out. checker: a printed black-and-white checkerboard, whose edges a clear liquid
# shifts and magnifies where the line of sight passes through it.
BACKDROPS = {"white": (0.8, 0.8), "grey": (0.3, 0.3), "checker": (0.08, 0.7)}
BACKDROP_HALF_SIZE_M = 0.25  # of the square mat centred on the container; the panel is as wide and half as high
BACKDROP_SQUARE_M = 0.01  # the checkerboard's squares

_mitsuba_lock = threading.Lock()  # Mitsuba's scalar variant is set process-wide; renders are serialised
_mitsuba: Any = None
_mesh_dir: Path | None = None
_mesh_cache: dict[tuple[str, str], str] = {}


@dataclass
class RenderResult:
    rgb: np.ndarray
    depth: np.ndarray
    masks: dict[str, np.ndarray]
    depths: dict[str, np.ndarray]
    intrinsics: Intrinsics
    camera_to_world: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    container_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def camera_pose(self) -> CameraPose:
        """The camera in the container's (catalogue) frame, in OpenCV's axis convention."""
        return CameraPose.from_mitsuba(self.camera_to_world, self.container_to_world)


def _mi() -> Any:
    global _mitsuba, _mesh_dir
    if _mitsuba is None:
        import mitsuba

        mitsuba.set_variant("scalar_rgb")
        _mitsuba = mitsuba
        _mesh_dir = Path(tempfile.mkdtemp(prefix="labpour-render-"))
        # Mitsuba reads the meshes at every scene load, so they live as long as the process. A multiprocessing
        # finaliser runs at the exit of the main process (multiprocessing's own atexit hook) and of a pool
        # worker, which skips atexit.
        multiprocessing.util.Finalize(None, shutil.rmtree, args=(_mesh_dir,), kwargs={"ignore_errors": True}, exitpriority=0)
    return _mitsuba


# --- catalogue adapters -------------------------------------------------------------------------


def _resolve_container(container: Any) -> Any:
    if isinstance(container, str):
        from labpour.core.containers import get_container

        return get_container(container)
    return container


def _mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, tuple):
        vertices, faces = mesh
    else:
        vertices, faces = mesh.vertices, mesh.faces
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _container_name(container: Any) -> str:
    return str(getattr(container, "name", type(container).__name__))


def _opening(container: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, unit axis (outwards) and radius of the container's opening in its frame."""
    opening = getattr(container, "opening", None)
    source = opening if opening is not None else container
    centre = None
    for attr in ("center", "centre", "opening_center", "opening_centre"):
        if getattr(source, attr, None) is not None:
            centre = np.asarray(getattr(source, attr), dtype=np.float64)
            break
    axis = None
    for attr in ("axis", "opening_axis", "normal"):
        if getattr(source, attr, None) is not None:
            axis = np.asarray(getattr(source, attr), dtype=np.float64)
            break
    radius = None
    for attr in ("radius", "inner_radius", "neck_radius", "opening_radius"):
        if getattr(source, attr, None) is not None:
            radius = float(getattr(source, attr))
            break
    if centre is None or axis is None or radius is None:
        raise TypeError(f"container {_container_name(container)!r} does not describe its opening")
    return centre, axis / np.linalg.norm(axis), radius


def _material(container: Any) -> str:
    material = str(getattr(container, "material", "glass")).lower()
    return "plastic" if "plastic" in material or material in {"ps", "pp", "pet", "polystyrene"} else "glass"


# --- geometry helpers ---------------------------------------------------------------------------


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    face_rows = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    face_rows["n"] = 3
    face_rows["i"] = faces
    with open(path, "wb") as out:
        out.write(header)
        out.write(vertices.astype("<f4").tobytes())
        out.write(face_rows.tobytes())


def _cached_ply(key: tuple[str, str], make: Any) -> str | None:
    if key not in _mesh_cache:
        vertices, faces = make()
        if len(faces) == 0:
            return None
        assert _mesh_dir is not None
        path = _mesh_dir / f"{len(_mesh_cache):05d}.ply"
        _write_ply(path, vertices, faces)
        _mesh_cache[key] = str(path)
    return _mesh_cache[key]


def _liquid_arrays(container: Any, volume_ml: float) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = _mesh_arrays(container.liquid_mesh(volume_ml))
    if len(vertices) == 0:
        return vertices, faces
    # Pull the liquid 0.3 mm off the wall so the two dielectric boundaries never coincide.
    centre = vertices[:, :2].mean(axis=0)
    half_extent = max(float(np.ptp(vertices[:, 0])), float(np.ptp(vertices[:, 1])), 1e-3) / 2.0
    shrink = max(0.9, 1.0 - 0.0003 / half_extent)
    shrunk = vertices.copy()
    shrunk[:, :2] = centre + (vertices[:, :2] - centre) * shrink
    shrunk[:, 2] = vertices[:, 2] + 0.0002
    return shrunk, faces


def _look_at(origin: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Mitsuba's camera-to-world convention: +z looks at the target, +y is up in the image."""
    forward = target - origin
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    if np.linalg.norm(left) < 1e-8:
        left = np.cross(np.array([1.0, 0.0, 0.0]), forward)
    left /= np.linalg.norm(left)
    new_up = np.cross(forward, left)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = left, new_up, forward, origin
    return matrix


def _backdrop_bsdf(mi: Any, reflectances: tuple[float, float], width_m: float, height_m: float) -> dict[str, Any]:
    dark, light = reflectances
    if dark == light:
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [dark] * 3}}
    # Mitsuba's checkerboard has two squares per unit of (u, v); a rectangle's (u, v) runs 0-1 across it.
    per_unit = [width_m / (2 * BACKDROP_SQUARE_M), height_m / (2 * BACKDROP_SQUARE_M), 1.0]
    texture = {
        "type": "checkerboard",
        "color0": {"type": "rgb", "value": [dark] * 3},
        "color1": {"type": "rgb", "value": [light] * 3},
        "to_uv": mi.ScalarTransform4f().scale(per_unit),
    }
    return {"type": "diffuse", "reflectance": texture}


def _backdrop_shapes(mi: Any, foot: np.ndarray, azimuth: float, reflectances: tuple[float, float]) -> dict[str, Any]:
    """The mat under the container (``foot``: its axis on the table) and the panel at the mat's edge away from a
    camera at ``azimuth``."""
    half = BACKDROP_HALF_SIZE_M
    mat = np.eye(4)
    mat[:3, 3] = foot + np.array([0.0, 0.0, 1e-4])  # just above the table, so the two never fight for a pixel
    away = -np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    centre = foot + half * away + np.array([0.0, 0.0, 0.5 * half])
    panel = _look_at(centre, centre - away, np.array([0.0, 0.0, 1.0]))
    return {
        "mat": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(mat.tolist()).scale([half, half, 1.0]),
            "bsdf": _backdrop_bsdf(mi, reflectances, 2 * half, 2 * half),
        },
        "panel": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(panel.tolist()).scale([half, 0.5 * half, 1.0]),
            "bsdf": _backdrop_bsdf(mi, reflectances, 2 * half, half),
        },
    }


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def _disk_to_world(centre: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray:
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = x * radius, y * radius, z, centre
    return matrix


def _background_texture(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A random table-top: plain with noise, checker, stripes or blobs, in random colours."""
    base = rng.uniform(0.05, 0.9, 3)
    other = rng.uniform(0.05, 0.9, 3)
    yy, xx = np.mgrid[0:size, 0:size] / size
    kind = rng.integers(0, 4)
    if kind == 0:
        weight = np.zeros((size, size))
    elif kind == 1:
        n = rng.integers(2, 12)
        weight = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float64)
    elif kind == 2:
        angle = rng.uniform(0, math.pi)
        weight = (np.sin((xx * math.cos(angle) + yy * math.sin(angle)) * rng.uniform(6, 40)) > 0).astype(np.float64)
    else:
        weight = np.zeros((size, size))
        for _ in range(rng.integers(3, 15)):
            cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.03, 0.25)
            weight = np.maximum(weight, ((xx - cx) ** 2 + (yy - cy) ** 2 < r * r).astype(np.float64))
    image = base[None, None, :] * (1 - weight[..., None]) + other[None, None, :] * weight[..., None]
    image += rng.normal(0, rng.uniform(0.0, 0.06), image.shape)
    return np.clip(image, 0.0, 1.0).astype(np.float32)


# --- rendering ----------------------------------------------------------------------------------


def _sensor(mi: Any, camera_to_world: np.ndarray, intrinsics: Intrinsics, spp: int, seed: int) -> dict[str, Any]:
    return {
        "type": "perspective",
        "fov": intrinsics.horizontal_fov_deg,
        "fov_axis": "x",
        "near_clip": NEAR_CLIP_M,
        "far_clip": 20.0,
        "to_world": mi.ScalarTransform4f(camera_to_world.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": intrinsics.width,
            "height": intrinsics.height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        # Stratified (multi-jittered) samples: less noise than independent ones at the same count.
        "sampler": {"type": "multijitter" if spp > 1 else "independent", "sample_count": spp, "seed": seed},
    }


def _depth_of(mi: Any, sensor: dict[str, Any], shapes: dict[str, Any], norms: np.ndarray) -> np.ndarray:
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": "dd.y:depth"}, "sensor": sensor, **shapes})
    ranges = np.array(mi.render(scene), dtype=np.float32)[..., 0]
    return np.where(ranges > 0, ranges / norms + NEAR_CLIP_M, 0.0).astype(np.float32)


def render_container_view(
    container: Any,
    volume_ml: float,
    *,
    seed: int,
    distance_m: float | None = None,
    width: int = 640,
    height: int = 480,
    spp: int = 8,
    method: str = "pbr",
    liquid_color: str | None = None,
    elevation_deg: float | None = None,
    azimuth_deg: float | None = None,
    look_at: tuple[float, float, float] | None = None,
    focal_px: float | None = None,
    backdrop: str | None = None,
) -> RenderResult:
    """Render one view; see the package docstring for the meaning of every argument."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    if backdrop is not None and backdrop not in BACKDROPS:
        raise ValueError(f"backdrop must be one of {sorted(BACKDROPS)} or None, not {backdrop!r}")
    if liquid_color is not None and liquid_color not in LIQUID_COLORS:
        raise ValueError(f"liquid_color must be one of {sorted(LIQUID_COLORS)}, not {liquid_color!r}")
    if width < 8 or height < 8 or spp < 1:
        raise ValueError("width and height must be at least 8 and spp at least 1")
    container = _resolve_container(container)
    volume_ml = float(volume_ml)
    if volume_ml < 0:
        raise ValueError("volume_ml must not be negative")
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    name = _container_name(container)
    material = _material(container)
    colour_name = liquid_color or str(rng.choice(list(LIQUID_COLORS)))
    # Log-uniform: as many views at 5–17 cm as at 17–60 cm, so small vessels are not always tiny.
    distance = (
        float(distance_m)
        if distance_m is not None
        else float(math.exp(rng.uniform(math.log(DISTANCE_RANGE_M[0]), math.log(DISTANCE_RANGE_M[1]))))
    )
    elevation = math.radians(elevation_deg if elevation_deg is not None else rng.uniform(45.0, 89.0))
    azimuth = math.radians(azimuth_deg if azimuth_deg is not None else rng.uniform(0.0, 360.0))
    yaw = float(rng.uniform(0, 2 * math.pi))
    roll = float(rng.normal(0.0, math.radians(10.0)))

    with _mitsuba_lock:
        mi = _mi()
        wall_vertices, wall_faces = _mesh_arrays(container.wall_mesh())
        wall_path = _cached_ply((name, "wall"), lambda: (wall_vertices, wall_faces))
        liquid_path = None
        if volume_ml > 0:
            liquid_path = _cached_ply((name, f"liquid:{volume_ml:.4f}"), lambda: _liquid_arrays(container, volume_ml))
        opening_centre, opening_axis, opening_radius = _opening(container)

        # Pose: the container stands on the table (its lowest point at z = 0 in the world), yawed.
        to_world = _rotation_z(yaw)
        to_world[2, 3] = -float(wall_vertices[:, 2].min())

        def world(point: np.ndarray) -> np.ndarray:
            return np.asarray((to_world @ np.append(point, 1.0))[:3])

        height_m = float(np.ptp(wall_vertices[:, 2]))
        liquid_centre = np.array([0.0, 0.0, 0.5 * opening_centre[2] * min(1.0, volume_ml / 100.0)])
        blend = rng.uniform(0.0, 0.6)
        target = world(opening_centre * (1 - blend) + liquid_centre * blend)
        target += rng.normal(0.0, 0.05 * height_m, 3) * np.array([1.0, 1.0, 0.5])
        if look_at is not None:  # a mounted camera aims where it was pointed (the draws above keep the seed's stream)
            target = world(np.asarray(look_at, dtype=np.float64))
        direction = np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        # The distance is from the opening, so the camera is always outside and above the mouth.
        origin = world(opening_centre) + distance * direction
        up_hint = np.array([-math.cos(azimuth), -math.sin(azimuth), 0.0])
        camera_to_world = _look_at(origin, target, up_hint)
        camera_to_world[:3, :3] = camera_to_world[:3, :3] @ np.array(
            [[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]]
        )

        intrinsics = D415_INTRINSICS_640x480.scaled(width, height)
        focal = float(focal_px) if focal_px is not None else intrinsics.fx
        intrinsics = Intrinsics(focal, focal, width / 2.0, height / 2.0, width, height)
        norms = intrinsics.ray_norms()
        shape_to_world = mi.ScalarTransform4f(to_world.tolist())
        table_texture = _background_texture(rng)
        texture_scale = float(rng.uniform(2.0, 12.0))
        table = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().scale([1.5, 1.5, 1.0]),
            "bsdf": {
                "type": "diffuse",
                "reflectance": {
                    "type": "bitmap",
                    "bitmap": mi.Bitmap(table_texture),
                    "raw": True,
                    "to_uv": mi.ScalarTransform4f().scale([texture_scale, texture_scale, 1.0]),
                },
            },
        }
        opening_disk = {
            "type": "disk",
            "to_world": mi.ScalarTransform4f((to_world @ _disk_to_world(opening_centre, opening_axis, opening_radius)).tolist()),
        }
        vessel_shape: dict[str, Any] = {"type": "ply", "filename": wall_path, "to_world": shape_to_world}
        liquid_shape: dict[str, Any] | None = (
            {"type": "ply", "filename": liquid_path, "to_world": shape_to_world} if liquid_path else None
        )

        gt_sensor = _sensor(mi, camera_to_world, intrinsics, 1, seed)
        depths = {
            "vessel": _depth_of(mi, gt_sensor, {"vessel": vessel_shape}, norms),
            "liquid": (
                _depth_of(mi, gt_sensor, {"liquid": liquid_shape}, norms)
                if liquid_shape
                else np.zeros((height, width), np.float32)
            ),
            "opening": _depth_of(mi, gt_sensor, {"opening": opening_disk}, norms),
        }
        masks = {key: value > 0 for key, value in depths.items()}
        surroundings: dict[str, Any] = {"table": table}
        if backdrop is not None:  # it draws nothing from the seed: the rest of the scene is the same without it
            surroundings.update(_backdrop_shapes(mi, world(np.zeros(3)), azimuth, BACKDROPS[backdrop]))
        sensor_depth = _depth_of(mi, gt_sensor, surroundings, norms)

        env_radiance = (rng.uniform(0.15, 0.8) * rng.uniform(0.8, 1.0, 3)).tolist()
        lamp_size = float(rng.uniform(0.15, 0.6))
        lamp_centre = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(0.6, 1.6)])
        lamp = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(_look_at(lamp_centre, np.zeros(3), np.array([0.0, 1.0, 0.0])).tolist()).scale(
                [lamp_size, lamp_size, 1.0]
            ),
            "emitter": {"type": "area", "radiance": float(rng.uniform(3.0, 15.0))},
        }
        tint = np.array(LIQUID_COLORS[colour_name]) ** rng.uniform(0.6, 1.4)

        if method == "pbr":
            if material == "glass":
                vessel_bsdf: dict[str, Any] = {"type": "dielectric", "int_ior": float(rng.uniform(1.47, 1.52))}
            else:
                vessel_bsdf = {
                    "type": "roughdielectric",
                    "int_ior": float(rng.uniform(1.49, 1.59)),
                    "alpha": float(rng.uniform(0.01, 0.06)),
                }
            shapes: dict[str, Any] = {**surroundings, "vessel": {**vessel_shape, "bsdf": vessel_bsdf}}
            if liquid_shape:
                shapes["liquid"] = {
                    **liquid_shape,
                    "bsdf": {
                        "type": "dielectric",
                        "int_ior": 1.335,
                        "specular_transmittance": {"type": "rgb", "value": tint.tolist()},
                    },
                }
            scene = mi.load_dict(
                {
                    "type": "scene",
                    "integrator": {"type": "path", "max_depth": 12, "rr_depth": 6},
                    "sensor": _sensor(mi, camera_to_world, intrinsics, spp, seed),
                    "env": {"type": "constant", "radiance": {"type": "rgb", "value": env_radiance}},
                    "lamp": lamp,
                    **shapes,
                }
            )
            linear = np.array(mi.render(scene), dtype=np.float32)
        else:
            scene = mi.load_dict(
                {
                    "type": "scene",
                    "integrator": {"type": "direct"},
                    "sensor": _sensor(mi, camera_to_world, intrinsics, spp, seed),
                    "env": {"type": "constant", "radiance": {"type": "rgb", "value": env_radiance}},
                    "lamp": lamp,
                    **surroundings,
                }
            )
            linear = np.array(mi.render(scene), dtype=np.float32)
            linear = _composite_transparent(linear, masks, depths, tint, material)
        rgb = _to_srgb8(linear)

    return RenderResult(
        rgb=rgb,
        depth=sensor_depth,
        masks=masks,
        depths=depths,
        intrinsics=intrinsics,
        camera_to_world=camera_to_world,
        container_to_world=to_world,
        meta={
            "container": name,
            "volume_ml": volume_ml,
            "material": material,
            "liquid_color": colour_name,
            "distance_m": distance,
            "elevation_deg": math.degrees(elevation),
            "azimuth_deg": math.degrees(azimuth),
            "seed": seed,
            "spp": spp,
            "method": method,
            "backdrop": backdrop,
            "width": width,
            "height": height,
            "seconds": time.perf_counter() - started,
        },
    )


def _composite_transparent(
    background: np.ndarray, masks: dict[str, np.ndarray], depths: dict[str, np.ndarray], tint: np.ndarray, material: str
) -> np.ndarray:
    """The rasteriser's look: liquid and walls alpha-blended over the background, edges brightened."""
    image = background.copy()
    liquid = masks["liquid"]
    image[liquid] = image[liquid] * (0.35 + 0.55 * tint) + 0.05 * tint
    vessel = masks["vessel"]
    gy, gx = np.gradient(depths["vessel"])
    edge = np.clip(np.hypot(gx, gy) * 200.0, 0.0, 1.0) * vessel
    haze = 0.1 if material == "glass" else 0.2
    image[vessel] = image[vessel] * (1 - haze) + haze * 0.8
    return np.asarray(image + edge[..., None] * 0.5)


def _to_srgb8(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(np.nan_to_num(linear[..., :3], nan=0.0, posinf=1.0), 0.0, 1.0)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
    return np.asarray(np.clip(srgb * 255.0 + 0.5, 0, 255).astype(np.uint8))
