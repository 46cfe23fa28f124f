"""A mesh file's axes and units, found from the body before fitting (model/fit.py): the up axis
is its long one among Y and Z and the unit is the one that makes it between 0.4 and 2.6 m across;
evidence that points nowhere is a FitError with a hint.
"""

from dataclasses import dataclass

import numpy as np

from model.errors import FitError

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


# (x, y, z) Y-up -> (x, -z, y) Z-up: the inverse of the service's glTF export, a proper rotation.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


BODY_SIZE_M = (0.4, 2.6)  # the largest extent of a body (height or arm span), any age


UP_RATIO = 1.4  # the up axis' extent over the other candidate's, at least


@dataclass
class Placement:
    up: str  # "y" or "z": the file's up axis
    unit: str  # "m", "cm" or "mm"
    up_detected: bool
    unit_detected: bool


def detect_placement(vertices: np.ndarray, up: str | None = None,
                     unit: str | None = None) -> Placement:
    """The file's up axis (Y or Z) and unit from the body's extents, unless given.

    Up is the long axis among Y and Z (a standing body is several times taller than deep), and
    it must be about as long as the longest extent (height against arm span); the unit is the
    one in which the largest extent is a body's size. Anything else is ambiguous: FitError.
    """
    extent = np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)
    if not np.isfinite(extent).all() or extent.max() <= 0:
        raise FitError("invalid_mesh", "The mesh has no extent.")
    up_detected = up is None
    if up is None:
        ey, ez = extent[1], extent[2]
        long, short = max(ey, ez), min(ey, ez)
        if long < UP_RATIO * short or long < 0.7 * extent.max():
            raise FitError("ambiguous_axes", (
                f"Cannot tell the up axis: the body spans {extent[0]:.4g} x {ey:.4g} x "
                f"{ez:.4g} (x, y, z), with no clear long axis among y and z. Pass ?up=y "
                "or ?up=z."))
        up = "y" if ey > ez else "z"
    unit_detected = unit is None
    if unit is None:
        size = extent.max()
        fits = [name for name, scale in UNITS.items()
                if BODY_SIZE_M[0] <= size * scale <= BODY_SIZE_M[1]]
        if len(fits) != 1:
            raise FitError("ambiguous_units", (
                f"Cannot tell the unit: the body is {size:.4g} units across, which is no "
                f"human size ({BODY_SIZE_M[0]}-{BODY_SIZE_M[1]} m) in metres, centimetres or "
                "millimetres. Pass ?unit=m, ?unit=cm or ?unit=mm."))
        unit = fits[0]
    size = extent.max() * UNITS[unit]
    if not BODY_SIZE_M[0] <= size <= BODY_SIZE_M[1]:
        raise FitError("implausible_size", (
            f"In {unit} the body is {size:.3g} m across, which is no human size "
            f"({BODY_SIZE_M[0]}-{BODY_SIZE_M[1]} m): is ?unit={unit} right?"))
    return Placement(up, unit, up_detected, unit_detected)


def to_anny_axes(vertices: np.ndarray, placement: Placement) -> np.ndarray:
    """File coordinates -> Anny axes (Z-up) and metres, float64."""
    vertices = np.asarray(vertices, dtype=np.float64) * UNITS[placement.unit]
    return vertices @ Y_UP_TO_Z_UP.T if placement.up == "y" else vertices
