"""A synthetic overhead camera: pinhole, lens distortion, tilt, blur, uneven light and noise (OpenCV).

World frame: the floor is z = 0 with x and y in m; the camera hangs above it
looking down. The robot is a white disc (Ø 55 mm) whose top plate is 30 mm
above the floor, on a black floor, carrying either two black dots of
different sizes (thesis §5: the big one ahead of the centre, the small one
behind it, so the heading is unique over 0…2π) or an ArUco marker.

Geometry is drawn with sub-pixel precision (``cv2.fillPoly`` with a fixed-point
shift and anti-aliasing) from points projected by ``cv2.projectPoints``, so the
lens distortion bends the edges as a real lens would.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from ..model import BODY_DIAMETER_M

#: Height of the Khepera's top plate above the floor, m.
PLATE_HEIGHT_M = 0.030
_SHIFT = 4  # fixed-point bits for sub-pixel drawing
_CIRCLE_POINTS = 96


class Marking(enum.Enum):
    """What is painted on the robot's top plate."""

    DOTS = "dots"  # thesis §5
    ARUCO = "aruco"


@dataclass(frozen=True)
class RobotLook:
    """Sizes of the robot's top plate and its markings, m."""

    diameter: float = BODY_DIAMETER_M
    plate_height: float = PLATE_HEIGHT_M
    big_dot_radius: float = 0.0065
    small_dot_radius: float = 0.0040
    dot_offset: float = 0.0130  # distance of each dot from the centre, along the heading
    marker_size: float = 0.036  # side of the ArUco marker
    marker_id: int = 7
    marking: Marking = Marking.DOTS
    white: int = 230
    black: int = 25


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and pose of the overhead camera.

    Parameters
    ----------
    width, height : int
        Resolution, px (default 640 × 480).
    focal : float
        Focal length in px at 640 px width; scaled with ``width``.
    distortion : tuple of 5 floats
        OpenCV (k1, k2, p1, p2, k3).
    centre : tuple of 2 floats
        Floor point below the camera, m.
    height_m : float
        Camera height above the floor, m.
    tilt_deg : float
        Rotation about the camera's x axis away from straight down, degrees.
    """

    width: int = 640
    height: int = 480
    focal: float = 800.0
    distortion: tuple[float, ...] = (-0.08, 0.02, 0.0005, -0.0003, 0.0)
    centre: tuple[float, float] = (0.25, 0.25)
    height_m: float = 1.0
    tilt_deg: float = 2.0

    @property
    def camera_matrix(self) -> np.ndarray:
        """K, 3 × 3."""
        f = self.focal * self.width / 640.0
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """The distortion coefficients as OpenCV wants them."""
        return np.asarray(self.distortion, dtype=float)

    @cached_property
    def extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """(rvec, tvec) of the world → camera transform."""
        down = np.diag([1.0, -1.0, -1.0])  # camera x = world x, camera y = −world y, optical axis = −z
        a = math.radians(self.tilt_deg)
        tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
        R = tilt @ down
        C = np.array([self.centre[0], self.centre[1], self.height_m])
        rvec, _ = cv2.Rodrigues(R)
        return rvec, -R @ C

    @property
    def position(self) -> np.ndarray:
        """The camera's centre in world coordinates, m."""
        rvec, tvec = self.extrinsics
        R, _ = cv2.Rodrigues(rvec)
        return -R.T @ tvec

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points (N, 3), with distortion."""
        rvec, tvec = self.extrinsics
        pixels, _ = cv2.projectPoints(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3), rvec, tvec,
                                      self.camera_matrix, self.dist_coeffs)
        return pixels.reshape(-1, 2)


@dataclass
class SyntheticCamera:
    """Renders grey-level frames of the robot at a given pose (seeded noise).

    Parameters
    ----------
    model : CameraModel
    robot : RobotLook
    noise_sigma : float
        Standard deviation of the pixel noise, grey levels.
    blur_sigma : float
        Gaussian blur, px (0 for none).
    vignetting : float
        Relative darkening at the image corners (uneven lighting).
    floor_level : int
        Grey level of the floor.
    seed : int
    """

    model: CameraModel = field(default_factory=CameraModel)
    robot: RobotLook = field(default_factory=RobotLook)
    noise_sigma: float = 5.0
    blur_sigma: float = 0.7
    vignetting: float = 0.25
    floor_level: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        w, h = self.model.width, self.model.height
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        # Brighter in one corner and darker towards the edges: light from one side plus vignetting.
        self._light = (1.0 - self.vignetting * r2 / 2) * (1.0 + 0.08 * (xx / w - 0.5))

    def _polygon(self, centre_xy, radius: float, z: float) -> np.ndarray:
        angles = np.linspace(0, 2 * np.pi, _CIRCLE_POINTS, endpoint=False)
        points = np.column_stack([centre_xy[0] + radius * np.cos(angles), centre_xy[1] + radius * np.sin(angles),
                                  np.full(_CIRCLE_POINTS, z)])
        return self.model.project(points)

    def _fill(self, canvas: np.ndarray, pixels: np.ndarray, level: int) -> None:
        fixed = np.round(pixels * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(canvas, [fixed], int(level), lineType=cv2.LINE_AA, shift=_SHIFT)

    def _draw_marker(self, canvas: np.ndarray, pose) -> None:
        look = self.robot
        x, y, theta = pose
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        side = 120
        marker = cv2.aruco.generateImageMarker(dictionary, look.marker_id, side)
        half = look.marker_size / 2
        c, s = math.cos(theta), math.sin(theta)
        # Marker corners (top-left, top-right, bottom-right, bottom-left) in the robot frame: its top edge
        # points along the heading, so corner 0 → 1 is the robot's +x direction.
        local = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
        world = np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1],
                                 np.full(4, look.plate_height)])
        pixels = self.model.project(world).astype(np.float32)
        source = np.array([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]], dtype=np.float32)
        warp = cv2.getPerspectiveTransform(source, pixels)
        levels = np.where(marker > 127, look.white, look.black).astype(np.uint8)
        warped = cv2.warpPerspective(levels, warp, (canvas.shape[1], canvas.shape[0]), flags=cv2.INTER_LINEAR,
                                     borderValue=0)
        mask = cv2.warpPerspective(np.full_like(levels, 255), warp, (canvas.shape[1], canvas.shape[0]),
                                   flags=cv2.INTER_LINEAR, borderValue=0).astype(float) / 255.0
        canvas[:] = canvas * (1 - mask) + warped * mask

    def _expose(self, canvas: np.ndarray) -> np.ndarray:
        """Uneven light, lens blur and sensor noise, then 8-bit grey levels."""
        canvas = canvas * self._light
        if self.blur_sigma > 0:
            canvas = cv2.GaussianBlur(canvas, (0, 0), self.blur_sigma)
        if self.noise_sigma > 0:
            canvas = canvas + self._rng.normal(0.0, self.noise_sigma, canvas.shape)
        return np.clip(np.round(canvas), 0, 255).astype(np.uint8)

    def render(self, pose, hide_dot: bool = False) -> np.ndarray:
        """A uint8 frame (height × width) of the robot at ``pose`` = (x, y, θ); ``hide_dot`` covers the small dot."""
        look = self.robot
        canvas = np.full((self.model.height, self.model.width), float(self.floor_level))
        x, y, theta = (float(v) for v in pose)
        self._fill(canvas, self._polygon((x, y), look.diameter / 2, look.plate_height), look.white)
        heading = np.array([math.cos(theta), math.sin(theta)])
        if look.marking is Marking.DOTS:
            big = np.array([x, y]) + look.dot_offset * heading
            small = np.array([x, y]) - look.dot_offset * heading
            self._fill(canvas, self._polygon(big, look.big_dot_radius, look.plate_height), look.black)
            if not hide_dot:
                self._fill(canvas, self._polygon(small, look.small_dot_radius, look.plate_height), look.black)
        else:
            self._draw_marker(canvas, (x, y, theta))
        return self._expose(canvas)

    def render_points(self, points_xy, radius: float = 0.004) -> np.ndarray:
        """A calibration frame: white discs on the floor (z = 0) at the given points."""
        canvas = np.full((self.model.height, self.model.width), float(self.floor_level))
        for point in np.asarray(points_xy, dtype=float):
            self._fill(canvas, self._polygon(point, radius, 0.0), self.robot.white)
        return self._expose(canvas)
