"""Real-robot state estimation from a calibrated top-down camera (OpenCV).

As in GEAR's real TurtleBot setup, the robot carries two coloured markers: the pose is
their midpoint and the heading the direction from the back (blue) marker to the front
(red) one. The pusher's object is found with the same colour filter.

* :class:`PlaneCalibration` maps pixels to world (x, y) on one horizontal plane (the
  markers' height) by a homography fitted to >= 4 known world points and their pixels.
* :func:`find_blob` thresholds an image in HSV and returns the centroid of the largest
  blob of a colour; :class:`MarkerNotFound` names the colour when there is none.
* :class:`RobotPoseEstimator` gives ``(x, y, theta)`` with ``theta = yaw / pi`` in
  (-1, 1], the LoCoBot env's convention; it refuses (``PoseEstimateError``) a pair of
  blobs whose world distance does not match the markers' known spacing, so a glare or
  a stray object is an error, never a silent wrong pose.
* :class:`ObjectPositionEstimator` gives the (x, y) of one coloured object.

Images are RGB uint8 unless ``bgr=True`` (OpenCV cameras deliver BGR).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class PoseEstimateError(RuntimeError):
    """The image does not give a trustworthy estimate."""


class MarkerNotFound(PoseEstimateError):
    """No blob of the marker's colour (at least ``min_area`` pixels) in the image."""

    def __init__(self, marker: str, detail: str = "") -> None:
        self.marker = marker
        msg = f"marker {marker!r} not found in the camera image"
        if detail:
            msg += f": {detail}"
        msg += "; check that it is in view and unoccluded, and the lighting / HSV range"
        super().__init__(msg)


@dataclass(frozen=True)
class ColourRange:
    """An HSV colour filter (OpenCV ranges: H in [0, 180), S and V in [0, 255]).

    name: what the colour marks (used in error messages).
    hue_ranges: one or more inclusive (low, high) hue intervals (red wraps around 0).
    min_saturation / min_value: lower bounds of S and V.
    min_area: blobs smaller than this many pixels are noise.
    """

    name: str
    hue_ranges: tuple[tuple[int, int], ...]
    min_saturation: int = 150
    min_value: int = 80
    min_area: int = 12

    def __post_init__(self) -> None:
        if not self.hue_ranges:
            raise ValueError(f"ColourRange {self.name!r} needs at least one hue range")
        for lo, hi in self.hue_ranges:
            if not 0 <= lo <= hi <= 180:
                raise ValueError(f"ColourRange {self.name!r}: hue range ({lo}, {hi}) must lie in [0, 180]")

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        out = np.zeros(hsv.shape[:2], dtype=np.uint8)
        for lo, hi in self.hue_ranges:
            low = np.array([lo, self.min_saturation, self.min_value], dtype=np.uint8)
            high = np.array([hi, 255, 255], dtype=np.uint8)
            out |= cv2.inRange(hsv, low, high)
        return out


RED = ColourRange("red", ((0, 8), (172, 180)))
BLUE = ColourRange("blue", ((105, 135),))


def find_blob(image: np.ndarray, colour: ColourRange, bgr: bool = False) -> np.ndarray:
    """Centroid (column, row) in pixels of the largest blob of ``colour``."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.dtype} {image.shape}")
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV if bgr else cv2.COLOR_RGB2HSV)
    mask = colour.mask(hsv)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        raise MarkerNotFound(colour.name, "no pixel passes the colour filter")
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas))
    if areas[best] < colour.min_area:
        raise MarkerNotFound(colour.name, f"largest blob has {int(areas[best])} px < {colour.min_area}")
    return centroids[1 + best].astype(np.float64)


@dataclass(frozen=True)
class PlaneCalibration:
    """Pixel -> world (x, y) on one plane, as a 3x3 homography."""

    homography: np.ndarray

    def __post_init__(self) -> None:
        if self.homography.shape != (3, 3):
            raise ValueError(f"homography must be 3x3, got {self.homography.shape}")

    @classmethod
    def from_correspondences(cls, pixels: np.ndarray, world_xy: np.ndarray) -> "PlaneCalibration":
        """Fit from >= 4 pixel (column, row) / world (x, y) pairs, no three collinear."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        world_xy = np.asarray(world_xy, dtype=np.float64).reshape(-1, 2)
        if len(pixels) != len(world_xy):
            raise ValueError(f"{len(pixels)} pixels but {len(world_xy)} world points")
        if len(pixels) < 4:
            raise ValueError(f"a homography needs at least 4 point pairs, got {len(pixels)}")
        h, _ = cv2.findHomography(pixels, world_xy, method=0)
        if h is None:
            raise ValueError("degenerate calibration points (collinear?): no homography")
        return cls(h)

    def to_world(self, pixels: np.ndarray) -> np.ndarray:
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        out = cv2.perspectiveTransform(pts, self.homography).reshape(-1, 2)
        return out.reshape(np.shape(pixels))


@dataclass(frozen=True)
class RobotPoseEstimator:
    """(x, y, theta = yaw / pi) of a robot with a front and a back marker.

    calibration: pixels -> world on the markers' plane.
    marker_spacing: world distance between the two markers' centres (m).
    spacing_tolerance: relative mismatch of the measured spacing that is refused.
    """

    calibration: PlaneCalibration
    marker_spacing: float
    front: ColourRange = RED
    back: ColourRange = BLUE
    spacing_tolerance: float = 0.25

    def estimate(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        front = self.calibration.to_world(find_blob(image, self.front, bgr))
        back = self.calibration.to_world(find_blob(image, self.back, bgr))
        delta = front - back
        spacing = float(np.hypot(*delta))
        if abs(spacing - self.marker_spacing) > self.spacing_tolerance * self.marker_spacing:
            raise PoseEstimateError(
                f"markers {self.front.name!r} and {self.back.name!r} are {spacing:.3f} m apart, "
                f"expected {self.marker_spacing:.3f} m: a blob is not a marker (glare, a stray "
                "object) or the calibration is off"
            )
        mid = 0.5 * (front + back)
        theta = np.arctan2(delta[1], delta[0]) / np.pi
        if theta <= -1.0:
            theta += 2.0
        return np.array([mid[0], mid[1], theta])


@dataclass(frozen=True)
class ObjectPositionEstimator:
    """World (x, y) of one coloured object (the pusher's puck) on a calibrated plane."""

    calibration: PlaneCalibration
    colour: ColourRange = RED

    def estimate(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        return self.calibration.to_world(find_blob(image, self.colour, bgr))
