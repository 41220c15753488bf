"""Gaze positions to viewing directions, for the angular (Pupil-style) dispersion and unit conversions.

Each space maps a 2-D gaze position to a unit direction vector from the eye (or scene camera):

- ``visual_deg``: ``x`` azimuth and ``y`` elevation in degrees, relative to straight ahead.
- ``scene_norm`` / ``scene_px`` / ``surface_norm``: a pinhole camera (or a flat surface seen
  frontally) with the given horizontal/vertical field of view; normalized coordinates have the
  origin bottom-left, pixels top-left.
- ``plane_mm``: a flat plane seen from ``eye_distance_mm`` above the point ``eye_over_mm``.

Defaults describe a Pupil Core scene camera (1280×720 px, about 82°×52°).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Geometry", "screen_norm_to_deg"]


class Geometry(BaseModel):
    """Viewing geometry used to turn positions into directions."""

    model_config = ConfigDict(extra="forbid")

    fov_x_deg: float = Field(default=82.1, gt=0, lt=180)
    fov_y_deg: float = Field(default=52.2, gt=0, lt=180)
    width_px: float = Field(default=1280.0, gt=0)
    height_px: float = Field(default=720.0, gt=0)
    eye_distance_mm: float = Field(default=500.0, gt=0)
    eye_over_mm: tuple[float, float] = (0.0, 0.0)

    def direction(self, x: float, y: float, space: str) -> tuple[float, float, float]:
        """Unit direction for one position in ``space``."""
        if space == "visual_deg":
            az, el = math.radians(x), math.radians(y)
            ce = math.cos(el)
            return (ce * math.sin(az), math.sin(el), ce * math.cos(az))
        if space in ("scene_norm", "surface_norm", "scene_px"):
            if space == "scene_px":
                u = x / self.width_px - 0.5
                v = 0.5 - y / self.height_px
            else:
                u, v = x - 0.5, y - 0.5
            dx = 2.0 * u * math.tan(math.radians(self.fov_x_deg) / 2.0)
            dy = 2.0 * v * math.tan(math.radians(self.fov_y_deg) / 2.0)
            dz = 1.0
        elif space == "plane_mm":
            dx, dy, dz = x - self.eye_over_mm[0], y - self.eye_over_mm[1], self.eye_distance_mm
        else:
            raise ValueError(f"no direction mapping for space {space!r}")
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        return (dx / n, dy / n, dz / n)


def screen_norm_to_deg(
    xn: np.ndarray,
    yn: np.ndarray,
    *,
    screen_width_mm: float,
    screen_height_mm: float,
    distance_mm: float,
    origin: str = "bottom-left",
) -> tuple[np.ndarray, np.ndarray]:
    """Normalized screen coordinates (0..1) to visual degrees from the screen centre.

    ``origin`` says where (0, 0) is: ``bottom-left`` (Pupil) or ``top-left`` (Tobii, screens).
    """
    if origin not in ("bottom-left", "top-left"):
        raise ValueError(f"origin must be 'bottom-left' or 'top-left', got {origin!r}")
    dx = (np.asarray(xn, dtype=np.float64) - 0.5) * screen_width_mm
    dy = (np.asarray(yn, dtype=np.float64) - 0.5) * screen_height_mm
    if origin == "top-left":
        dy = -dy
    return np.degrees(np.arctan2(dx, distance_mm)), np.degrees(np.arctan2(dy, distance_mm))
