"""The LabPour container catalogue: the twelve LabLiquidVolume containers with their geometry.

Usage::

    from labpour.core.containers import CONTAINERS, get_container, UnknownContainerError

    bottle = get_container("Gibco_500mL")
    bottle.brim_volume_ml                     # computed from the geometry
    bottle.reference_brim_ml                  # the dataset's vessel volume (paper-facts section 2)
    bottle.interior_volume_ml(0.05)           # liquid volume at 50 mm fill height, upright
    bottle.fill_height_for_volume(300.0, tilt_rad=0.4)
    bottle.liquid_exit_point(1.2)             # lip point the liquid leaves over, container frame
    bottle.pour_onset_tilt_rad(300.0)         # tilt at which 300 mL starts to flow
    v, f = bottle.wall_mesh()                 # closed shell with wall thickness (numpy arrays)

Container frame (all lengths in metres): origin at the centre of the inside bottom, +z along the
container axis towards the opening when the container stands upright. Tubes, beakers and bottles stand on
their base. Cell-culture flasks "stand" on their back wall with the neck up: +z runs along the flask's
length towards the neck, +x is the growth surface (the face it lies on in the incubator), -x the top face
and y the width; lying flat in the incubator is a tilt of +90 degrees.

Tilt: a rotation by ``tilt_rad`` about the container's y axis through the origin, positive tilting the
opening towards +x (the pouring side; a beaker's spout is at +x). ``tilt_axis="x"`` tilts about x instead
(+z towards +y, sideways). After a tilt about y, world "up" expressed in the container frame is
``(-sin tilt, 0, cos tilt)`` (``world_up``) and a *fill height* is the world height of the free surface
above the origin. Upright, the fill height is the liquid depth above the inside bottom.

Every number carries its provenance: ``source`` names the manufacturer data used and ``estimated_fields``
lists the parameters that are estimates. ``calibrated_fields`` (a subset) lists estimated parameters that
were chosen so that the computed brim volume meets a measured one, ``calibration_target`` says which:
the dataset's (``reference_brim_ml``; the brim comparison is then a consistency check, not a validation)
or the manufacturer's (``manufacturer_brim_ml``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from ._geometry import (
    FloatArray,
    IntArray,
    Stations,
    clip_below_plane,
    is_watertight,
    mesh_volume,
    ring_points,
    shell_mesh,
    stack_mesh,
)
from ._geometry import write_obj as _write_obj
from ._shapes import BUILDERS, MM, Built, tube_from_profile

__all__ = [
    "CONTAINERS",
    "CONTAINER_NAMES",
    "Container",
    "Opening",
    "TiltAxis",
    "UnknownContainerError",
    "get_container",
    "is_watertight",
    "mesh_volume",
    "tilt_rotate_about_y",
    "tilt_rotation",
    "world_up",
]

ML_PER_M3 = 1e6
MeshPart = Literal["interior", "outer", "wall", "liquid"]


class UnknownContainerError(KeyError):
    """Raised for a container name that is not in the catalogue; the message lists the known names."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.known = tuple(CONTAINER_NAMES)
        super().__init__(f"unknown container {name!r}; known containers: {', '.join(self.known)}")

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


TiltAxis = Literal["y", "x"]


def tilt_rotation(tilt_rad: float, tilt_axis: TiltAxis = "y") -> FloatArray:
    """Rotation matrix container frame -> world frame for a tilt about the container's y (or x) axis.

    About y a positive tilt moves +z towards +x (the pouring side); about x it moves +z towards +y."""
    s, c = math.sin(tilt_rad), math.cos(tilt_rad)
    if tilt_axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    _check_axis(tilt_axis)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def tilt_rotate_about_y(vectors: FloatArray, tilt_rad: FloatArray) -> FloatArray:
    """``tilt_rotation(tilt) @ v`` about y for many vectors and tilts at once: ``vectors`` is ``tilt_rad.shape`` × 3,
    the result too (each component written out, so it matches the matrix product)."""
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.stack([c * x + s * z, y, c * z - s * x], axis=-1)


def world_up(tilt_rad: float, tilt_axis: TiltAxis = "y") -> FloatArray:
    """World +z expressed in the container frame after a tilt."""
    if tilt_axis == "x":
        return np.array([0.0, -math.sin(tilt_rad), math.cos(tilt_rad)])
    _check_axis(tilt_axis)
    return np.array([-math.sin(tilt_rad), 0.0, math.cos(tilt_rad)])


def _check_axis(tilt_axis: str) -> None:
    if tilt_axis not in ("x", "y"):
        raise ValueError(f"tilt_axis must be 'y' (pouring plane) or 'x', not {tilt_axis!r}")


@dataclass(frozen=True)
class Opening:
    """The container's mouth in the container frame."""

    centre: tuple[float, float, float]  # m, centre of the rim
    radius: float  # m, inner radius of the neck (or of the open top)
    axis: tuple[float, float, float]  # unit vector out of the container along the neck


@dataclass(frozen=True, eq=False)  # one instance per name: identity equality, hashable (usable as a cache key)
class Container:
    name: str
    product: str
    shape: str
    material: Literal["glass", "plastic"]
    nominal_ml: float
    reference_brim_ml: float
    manufacturer_brim_ml: float | None
    wall_thickness_m: float
    parameters_mm: Mapping[str, float]
    source: str
    estimated_fields: frozenset[str]
    calibrated_fields: frozenset[str]
    calibration_target: str
    notes: str
    brim_reference_note: str
    pour_start_tilt_rad: float
    # Horizontal distance (m) from the exit point to the point where a slow pour's stream crosses the
    # receiver's rim height, measured along the pour direction; None where not measured.
    pour_landing_offset_m: float | None
    pour_landing_offset_note: str
    _built: Built = field(repr=False, compare=False)
    _grasp: tuple[float, float, float] = field(repr=False, compare=False)
    _grasp_note: str = field(repr=False, compare=False)

    @property
    def brim_check_is_independent(self) -> bool:
        """True when no parameter was tuned to the dataset's brim volume, so comparing with it tests the model."""
        return self.calibration_target != "reference_brim_ml"

    # ---------------------------------------------------------------- dimensions

    @property
    def dimensions_m(self) -> dict[str, float]:
        """The catalogue parameters in metres (angles stay in degrees, flags as 0/1)."""
        return {k: (v if k.endswith("_deg") or k == "self_standing" else v * MM) for k, v in self.parameters_mm.items()}

    @property
    def inner_stations(self) -> Stations:
        return self._built.inner

    @property
    def outer_stations(self) -> Stations:
        return self._built.outer

    @property
    def rim_height_m(self) -> float:
        return self._built.rim_z

    @property
    def brim_height_m(self) -> float:
        """Upright fill height at which the container overflows (a beaker at its spout)."""
        return self._built.brim_z

    @property
    def fill_line_height_m(self) -> float:
        """Highest usable upright fill height: the neck base for necked containers, the brim otherwise."""
        return self._built.fill_line_z

    @property
    def outer_height_m(self) -> float:
        return self._built.outer.z_top - self._built.outer.z_bottom

    @property
    def outer_bounding_box_m(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned box (min corner, max corner) of the outside hull in the container frame."""
        st = self._built.outer
        lo = np.array([float((st.cx - st.a).min()), float(-st.b.max()), st.z_bottom])
        hi = np.array([float((st.cx + st.a).max()), float(st.b.max()), st.z_top])
        return lo, hi

    @property
    def opening(self) -> Opening:
        st = self._built.inner
        return Opening(
            centre=(float(st.cx[-1]), 0.0, st.z_top),
            radius=self._built.neck_radius,
            axis=self._built.neck_axis,
        )

    # ---------------------------------------------------------------- volumes

    @cached_property
    def brim_volume_ml(self) -> float:
        """Volume filled upright to the brim (computed from the geometry)."""
        return float(self._built.inner.volume_below(self.brim_height_m)) * ML_PER_M3

    @cached_property
    def capacity_ml(self) -> float:
        """Maximum usable liquid: upright, filled to the fill line (neck base, or brim for open containers)."""
        return float(self._built.inner.volume_below(self.fill_line_height_m)) * ML_PER_M3

    @cached_property
    def cavity_volume_ml(self) -> float:
        """Whole interior up to the rim (equals brim volume except for a beaker's spout)."""
        return self._built.inner.volume * ML_PER_M3

    def interior_volume_ml(
        self, fill_height_m: float | FloatArray, tilt_rad: float = 0.0, tilt_axis: TiltAxis = "y"
    ) -> float | FloatArray:
        """Liquid volume (mL) below a horizontal free surface at ``fill_height_m`` above the origin.

        The cavity is treated as closed at the rim, so this is the volume of cavity below the surface; liquid
        above the exit lip would in reality have left (see ``retained_volume_ml``). Accepts arrays.
        """
        h = np.asarray(fill_height_m, dtype=np.float64)
        if tilt_rad == 0.0:
            out = self._built.inner.volume_below(h) * ML_PER_M3
            out = np.where(h <= self._built.inner.z_bottom, 0.0, out)
        else:
            _check_axis(tilt_axis)
            out = self._built.inner.volume_below_plane(h, float(tilt_rad), tilt_axis) * ML_PER_M3
        return float(out) if np.ndim(fill_height_m) == 0 else np.asarray(out, dtype=np.float64)

    def fill_height_for_volume(self, volume_ml: float, tilt_rad: float = 0.0, tilt_axis: TiltAxis = "y") -> float:
        """Inverse of ``interior_volume_ml``: the surface height holding ``volume_ml`` (mL)."""
        from scipy.optimize import brentq  # imported lazily: scipy adds ~0.3 s to the catalogue's import

        if not 0.0 <= volume_ml <= self.cavity_volume_ml * (1 + 1e-9):
            raise ValueError(f"volume {volume_ml} mL outside 0..{self.cavity_volume_ml:.1f} mL of {self.name}")
        _check_axis(tilt_axis)
        lo, hi = self._built.inner.height_range(float(tilt_rad), tilt_axis)
        if volume_ml <= 0.0:
            return lo
        if volume_ml >= self.cavity_volume_ml:
            return hi
        if tilt_rad == 0.0:
            return float(brentq(lambda h: float(self._built.inner.volume_below(h)) * ML_PER_M3 - volume_ml, lo, hi, xtol=1e-10))

        def excess(h: float) -> float:
            return float(self.interior_volume_ml(h, tilt_rad, tilt_axis)) - volume_ml

        if excess(lo) >= 0.0:
            return lo
        if excess(hi) <= 0.0:
            return hi
        return float(brentq(excess, lo, hi, xtol=1e-9, rtol=1e-12))

    def retained_volume_ml(self, tilt_rad: float, tilt_axis: TiltAxis = "y") -> float:
        """Largest volume that stays in the container at this tilt (free surface through the exit lip)."""
        if tilt_rad == 0.0:
            return self.brim_volume_ml
        lip = self.liquid_exit_point(tilt_rad, tilt_axis)
        h = float(world_up(tilt_rad, tilt_axis) @ lip)
        return float(self.interior_volume_ml(h, tilt_rad, tilt_axis))

    def pour_onset_tilt_rad(self, volume_ml: float, tilt_axis: TiltAxis = "y") -> float:
        """Tilt at which ``volume_ml`` starts to flow over the exit lip (0 if it overflows upright)."""
        from scipy.optimize import brentq

        if not 0.0 < volume_ml <= self.cavity_volume_ml * (1 + 1e-9):
            raise ValueError(f"volume {volume_ml} mL outside (0, {self.cavity_volume_ml:.1f}] mL of {self.name}")
        if volume_ml >= self.brim_volume_ml:
            return 0.0
        return float(brentq(lambda t: self.retained_volume_ml(t, tilt_axis) - volume_ml, 1e-6, math.pi - 1e-6, xtol=1e-7))

    # ---------------------------------------------------------------- pouring geometry

    @cached_property
    def _lip_points(self) -> FloatArray:
        st = self._built.inner
        pts = ring_points(
            st.z_top, float(st.cx[-1]), float(st.a[-1]), float(st.b[-1]), float(st.r[-1]), 128, area_preserving=False
        )
        # Add the four points on the section's axes so the +x lip lies exactly in the pouring plane y = 0.
        cx, a, b, z = float(st.cx[-1]), float(st.a[-1]), float(st.b[-1]), st.z_top
        axes = np.array([[cx + a, 0.0, z], [cx, b, z], [cx - a, 0.0, z], [cx, -b, z]])
        pts = np.concatenate([pts, axes])
        if self._built.spout_drop > 0:
            spout = np.array([[float(st.cx[-1] + st.a[-1]), 0.0, self.brim_height_m]])
            pts = np.concatenate([pts, spout])
        return pts

    def liquid_exit_point(self, tilt_rad: float, tilt_axis: TiltAxis = "y") -> FloatArray:
        """Lip point over which liquid leaves at this tilt: the lowest point of the mouth (container frame, m).

        Ties (upright) go to the pouring side +x, so ``liquid_exit_point(0)`` is the lip a pour starts over.
        """
        pts = self._lip_points
        height = pts @ world_up(tilt_rad, tilt_axis)
        side = 0 if tilt_axis == "y" else 1
        height = height - 1e-9 * (pts[:, side] - pts[:, side].min())  # prefer the tilt side among equals
        return np.array(pts[int(np.argmin(height))], dtype=np.float64)

    @property
    def exit_point(self) -> FloatArray:
        """The pouring lip (+x side of the mouth; a beaker's spout), container frame, m."""
        return self.liquid_exit_point(1e-6)

    @property
    def default_grasp_point(self) -> FloatArray:
        """A documented default tool centre point in the container frame (see ``grasp_note``)."""
        return np.array(self._grasp)

    @property
    def grasp_note(self) -> str:
        return self._grasp_note

    def pour_lever(self, tilt_rad: float, grasp_point: FloatArray | None = None) -> tuple[float, float]:
        """Distance l (m) from the grasp point to the exit point and the elevation angle (rad) of that vector.

        The angle is measured in the pouring plane (world x-z) from world +x (the pouring direction) towards
        world +z: positive when the exit point lies above the grasp point.
        """
        g = self.default_grasp_point if grasp_point is None else np.asarray(grasp_point, dtype=np.float64)
        d = tilt_rotation(tilt_rad) @ (self.liquid_exit_point(tilt_rad) - g)
        return float(math.hypot(d[0], d[2])), float(math.atan2(d[2], d[0]))

    # ---------------------------------------------------------------- meshes

    def _mesh(self, part: str, corner_segments: int) -> tuple[FloatArray, IntArray]:
        cache: dict[tuple[str, int], tuple[FloatArray, IntArray]] = self.__dict__.setdefault("_mesh_cache", {})
        key = (part, int(corner_segments))
        if key not in cache:
            if corner_segments < 2:
                raise ValueError("corner_segments must be at least 2")
            if part == "interior":
                cache[key] = stack_mesh(self._built.inner, key[1])
            elif part == "outer":
                cache[key] = stack_mesh(self._built.outer, key[1])
            else:
                cache[key] = shell_mesh(self._built.inner, self._built.outer, key[1])
        return cache[key]

    def interior_mesh(self, corner_segments: int = 24) -> tuple[FloatArray, IntArray]:
        """Closed, outward-oriented mesh of the liquid cavity (closed at the rim). (vertices N x 3, faces M x 3)

        ``corner_segments`` points per quarter circle of every cross-section (a circle has four times as many).
        """
        v, f = self._mesh("interior", corner_segments)
        return v.copy(), f.copy()

    def outer_mesh(self, corner_segments: int = 24) -> tuple[FloatArray, IntArray]:
        """Closed, outward-oriented mesh of the outside hull (closed at the rim)."""
        v, f = self._mesh("outer", corner_segments)
        return v.copy(), f.copy()

    def wall_mesh(self, corner_segments: int = 24) -> tuple[FloatArray, IntArray]:
        """Closed solid shell of the wall (outer hull minus cavity), open to the cavity at the mouth."""
        v, f = self._mesh("wall", corner_segments)
        return v.copy(), f.copy()

    def liquid_mesh(
        self,
        volume_ml: float,
        tilt_rad: float = 0.0,
        tilt_axis: TiltAxis = "y",
        corner_segments: int = 24,
        inset_m: float = 0.0,
    ) -> tuple[FloatArray, IntArray]:
        """Closed mesh of the liquid body holding ``volume_ml`` at this tilt, in the container frame.

        The free surface is placed for the exact volume; ``inset_m`` then pulls the wetted surface in from
        the walls by that distance (for renderers that must not have the liquid and the glass share faces),
        which lowers the mesh's volume by about the wetted area times the inset.
        """
        h = self.fill_height_for_volume(volume_ml, tilt_rad, tilt_axis)
        if volume_ml <= 0.0:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
        if inset_m < 0.0:
            raise ValueError("inset_m must not be negative")
        if inset_m > 0.0:
            st = self._built.inner
            if inset_m >= 0.25 * float(np.minimum(st.a, st.b).max()):
                raise ValueError(f"inset_m {inset_m} m too large for {self.name}")
            a, b = np.maximum(st.a - inset_m, 1e-5), np.maximum(st.b - inset_m, 1e-5)
            r = np.minimum(np.maximum(st.r - inset_m, 5e-6), np.minimum(a, b))
            z = st.z.copy()
            z[0] += inset_m
            inner = Stations(z, st.cx.copy(), a, b, r)
            v, f = stack_mesh(inner, corner_segments)
        else:
            v, f = self._mesh("interior", corner_segments)
            if volume_ml >= self.cavity_volume_ml:
                return v.copy(), f.copy()
        return clip_below_plane(v, f, world_up(tilt_rad, tilt_axis), h)

    def write_obj(
        self,
        path: str,
        part: MeshPart = "wall",
        volume_ml: float = 0.0,
        tilt_rad: float = 0.0,
        corner_segments: int = 24,
    ) -> None:
        """Write one of the meshes as a Wavefront OBJ file (metres, container frame)."""
        if part == "liquid":
            v, f = self.liquid_mesh(volume_ml, tilt_rad, corner_segments=corner_segments)
        elif part in ("interior", "outer", "wall"):
            v, f = self._mesh(part, corner_segments)
        else:
            raise ValueError(f"unknown mesh part {part!r}")
        _write_obj(path, v, f, name=f"{self.name}_{part}")

    # ---------------------------------------------------------------- wire form

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (for GET /containers and documentation)."""
        op = self.opening
        return {
            "name": self.name,
            "product": self.product,
            "shape": self.shape,
            "material": self.material,
            "nominal_ml": self.nominal_ml,
            "reference_brim_ml": self.reference_brim_ml,
            "manufacturer_brim_ml": self.manufacturer_brim_ml,
            "brim_volume_ml": round(self.brim_volume_ml, 2),
            "capacity_ml": round(self.capacity_ml, 2),
            "wall_thickness_m": self.wall_thickness_m,
            "outer_height_m": round(self.outer_height_m, 6),
            "outer_bounding_box_m": [[round(float(x), 6) for x in corner] for corner in self.outer_bounding_box_m],
            "opening": {"centre_m": list(op.centre), "radius_m": op.radius, "axis": list(op.axis)},
            "exit_point_m": [round(float(x), 6) for x in self.exit_point],
            "dimensions_m": self.dimensions_m,
            "source": self.source,
            "estimated_fields": sorted(self.estimated_fields),
            "calibrated_fields": sorted(self.calibrated_fields),
            "calibration_target": self.calibration_target,
            "brim_reference_note": self.brim_reference_note,
        }


# -------------------------------------------------------------------- catalogue loading


def _grasp_for(
    built: Built, spec: Mapping[str, Any], exit_point: Callable[[float], FloatArray]
) -> tuple[tuple[float, float, float], str]:
    pour = spec.get("pour", {})
    if "lever_m" in pour:
        tilt = float(pour["start_tilt_rad"])
        lever = float(pour["lever_m"])
        angle = float(pour["lever_angle_rad"])
        exit_at = exit_point(tilt)
        # The grasp point is placed so that at the pour's start tilt the exit point lies at distance l and
        # elevation angle alpha_start from it, in the pouring plane.
        world = np.array([lever * math.cos(angle), 0.0, lever * math.sin(angle)])
        g = exit_at - tilt_rotation(tilt).T @ world
        return (float(g[0]), float(g[1]), float(g[2])), str(pour.get("note", ""))
    z = 0.5 * built.fill_line_z
    return (float(built.inner.cx[0]), 0.0, z), "on the container axis at half the fill-line height (default)"


def _load() -> dict[str, Container]:
    text = resources.files(__package__).joinpath("catalogue.toml").read_text(encoding="utf-8")
    data = tomllib.loads(text)
    out: dict[str, Container] = {}
    for name, spec in data["containers"].items():
        params = {k: float(v) for k, v in spec["parameters_mm"].items()}
        built = tube_from_profile(params, spec["profile_mm"]) if spec["shape"] == "tube" else BUILDERS[spec["shape"]](params)
        estimated = frozenset(spec.get("estimated_fields", []))
        calibrated = frozenset(spec.get("calibrated_fields", []))
        unknown = (estimated | calibrated) - set(params)
        if unknown:
            raise ValueError(f"{name}: estimated/calibrated fields not among parameters: {sorted(unknown)}")
        if not calibrated <= estimated:
            raise ValueError(f"{name}: calibrated fields must also be listed as estimated")
        if bool(calibrated) != ("calibration_target" in spec):
            raise ValueError(f"{name}: calibrated fields and calibration_target go together")
        pour = spec.get("pour", {})
        container = Container(
            name=name,
            product=spec["product"],
            shape=spec["shape"],
            material=spec["material"],
            nominal_ml=float(spec["nominal_ml"]),
            reference_brim_ml=float(spec["reference_brim_ml"]),
            manufacturer_brim_ml=float(spec["manufacturer_brim_ml"]) if "manufacturer_brim_ml" in spec else None,
            wall_thickness_m=params["wall"] * MM,
            parameters_mm=MappingProxyType(params),
            source=spec["source"],
            estimated_fields=estimated,
            calibrated_fields=calibrated,
            calibration_target=str(spec.get("calibration_target", "")),
            notes=spec.get("notes", ""),
            brim_reference_note=spec.get("brim_reference_note", ""),
            pour_start_tilt_rad=float(pour.get("start_tilt_rad", 0.0)),
            pour_landing_offset_m=float(pour["landing_offset_m"]) if "landing_offset_m" in pour else None,
            pour_landing_offset_note=str(pour.get("landing_offset_note", "")),
            _built=built,
            _grasp=(0.0, 0.0, 0.0),
            _grasp_note="",
        )
        grasp, note = _grasp_for(built, spec, container.liquid_exit_point)
        object.__setattr__(container, "_grasp", grasp)
        object.__setattr__(container, "_grasp_note", note)
        out[name] = container
    return out


CONTAINER_NAMES: tuple[str, ...] = ()
CONTAINERS: Mapping[str, Container] = MappingProxyType(_load())
CONTAINER_NAMES = tuple(CONTAINERS)


def get_container(name: str) -> Container:
    """The catalogue entry for a short name (e.g. ``"Gibco_500mL"``); raises ``UnknownContainerError``."""
    try:
        return CONTAINERS[name]
    except KeyError:
        raise UnknownContainerError(name) from None
