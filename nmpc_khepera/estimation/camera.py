"""A synthetic overhead camera: pinhole, lens distortion, tilt, blur, uneven light and noise (OpenCV).

World frame: the floor is z = 0 with x and y in m; the camera hangs above it
looking down. The robot is a white disc (Ø 55 mm) whose top plate is 30 mm
above the floor, on a black floor, carrying either two black dots of
different sizes (thesis §5: the big one ahead of the centre, the small one
behind it, so the heading is unique over 0…2π) or an ArUco marker. The
obstacles on the table (``Problem.obstacles``) are grey discs on the floor
(:data:`OBSTACLE_LEVEL`), under the robot: a dark grey, not white, so that
no detector takes one for the robot.

Geometry is drawn with sub-pixel precision (``cv2.fillPoly`` with a fixed-point
shift and anti-aliasing) from points projected by ``cv2.projectPoints``, so the
lens distortion bends the edges as a real lens would.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..model import BODY_DIAMETER_M
from ..world import Obstacle

if TYPE_CHECKING:
    from ..problem import Problem

#: Height of the Khepera's top plate above the floor, m.
PLATE_HEIGHT_M = 0.030
#: Grey level of an obstacle: a dark grey, 4 noise σ above the floor and far below the white plate. A brighter
#: grey (≥ 60) filling a large part of the frame pulls the detectors' per-frame Otsu threshold below itself: the
#: post then counts as white (a 5 cm post at 90, a 2 cm one at 120 already).
OBSTACLE_LEVEL = 40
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


def camera_for(problem: Problem, margin_m: float = 0.10, base: CameraModel | None = None) -> CameraModel:
    """A camera placed to see ``problem``: its start pose and its reference over the run, plus a margin.

    The view is centred on the box around the start pose and the reference sampled at the run's
    times, grown by ``margin_m`` and the robot's radius. The camera rises above ``base.height_m``
    only as far as that box needs (lower would enlarge the robot beyond what the detectors are
    tested at); tilt and distortion are accounted for by projecting the box's outline.

    Parameters
    ----------
    problem : Problem
    margin_m : float
        Floor seen beyond the robot's outline at the box's edges, m.
    base : CameraModel, optional
        Intrinsics, distortion, tilt and the lowest height; default :class:`CameraModel`.

    Returns
    -------
    CameraModel
        ``base`` with ``centre`` and ``height_m`` set.
    """
    base = base if base is not None else CameraModel()
    times = np.arange(problem.steps + 1) * problem.dt
    path = problem.reference.sample(times)
    xs = np.append(path.x, problem.x0[0])
    ys = np.append(path.y, problem.x0[1])
    grow = margin_m + BODY_DIAMETER_M / 2
    (x0, x1), (y0, y1) = (xs.min() - grow, xs.max() + grow), (ys.min() - grow, ys.max() + grow)
    # The box's outline at the plate's height (the part of the robot nearest the camera).
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    along = np.linspace(0.0, 1.0, 32, endpoint=False)[:, None]
    rim = np.vstack([a + (b - a) * along for a, b in zip(corners[:-1], corners[1:])])
    outline = np.column_stack([rim, np.full(len(rim), PLATE_HEIGHT_M)])
    f = base.camera_matrix[0, 0]
    # The pinhole height that fits the box, then corrections for tilt (re-centre) and distortion (rise).
    height_m = max(base.height_m, (x1 - x0) / 2 * f / (base.width / 2), (y1 - y0) / 2 * f / (base.height / 2))
    model = dataclasses.replace(base, centre=(float(x0 + x1) / 2, float(y0 + y1) / 2), height_m=float(height_m))
    middle = (np.array([base.width, base.height]) - 1) / 2
    for _ in range(200):
        # Shift the camera so that the box's projection is centred (the tilt moves it off centre).
        pixels = model.project(outline)
        du, dv = (pixels.min(axis=0) + pixels.max(axis=0)) / 2 - middle
        depth = model.height_m - PLATE_HEIGHT_M
        model = dataclasses.replace(model, centre=(model.centre[0] + float(du) * depth / f,
                                                   model.centre[1] - float(dv) * depth / f))
        pixels = model.project(outline)
        if pixels.min() >= 0 and np.all(pixels.max(axis=0) <= 2 * middle):
            return model
        model = dataclasses.replace(model, height_m=model.height_m * 1.02)
    raise RuntimeError("camera_for: no camera height up to 50 × base.height_m fits the box")


@dataclass
class SyntheticCamera:
    """Renders grey-level frames of the robot at a given pose (seeded noise).

    Everything that does not depend on the pose is made once per camera: the lit
    and blurred floor, and a bank of Gaussian noise. A frame is then the floor plus
    a window of the bank at a seeded random offset, with the robot drawn, lit and
    blurred only in a box around its projection. Windows of one i.i.d. bank are
    themselves i.i.d. N(0, σ²) per frame (consecutive frames share shifted noise,
    which no detector here can see).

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
    obstacles : tuple of Obstacle
        Drawn as discs of ``obstacle_level`` on the floor (z = 0, their footprint), under the robot.
    obstacle_level : int
        Grey level of the obstacles.
    """

    model: CameraModel = field(default_factory=CameraModel)
    robot: RobotLook = field(default_factory=RobotLook)
    noise_sigma: float = 5.0
    blur_sigma: float = 0.7
    vignetting: float = 0.25
    floor_level: int = 20
    seed: int = 0
    obstacles: tuple[Obstacle, ...] = ()
    obstacle_level: int = OBSTACLE_LEVEL

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        w, h = self.model.width, self.model.height
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        # Brighter in one corner and darker towards the edges: light from one side plus vignetting.
        self._light = ((1.0 - self.vignetting * r2 / 2) * (1.0 + 0.08 * (xx / w - 0.5))).astype(np.float32)
        angles = np.linspace(0, 2 * np.pi, _CIRCLE_POINTS, endpoint=False)
        self._circle = (np.cos(angles), np.sin(angles))
        # The ground as drawn, before light and blur: the floor and the obstacles on it (they do not move).
        self.obstacles = tuple(self.obstacles)
        self._ground = np.full((h, w), np.float32(self.floor_level), dtype=np.float32)
        if self.obstacles:
            outlines = self._polygons([(o.x, o.y) for o in self.obstacles], [o.radius for o in self.obstacles], 0.0)
            for outline in outlines:
                self._fill(self._ground, outline, self.obstacle_level)
        self._floor = self._blur(self._light * self._ground)
        # Two frames' worth of noise, so that any offset below one frame gives a whole window.
        size = w * h * (2 if self.noise_sigma > 0 else 1)
        self._noise = self._rng.normal(0.0, self.noise_sigma, size).astype(np.float32)
        # The blur's reach: pixels this far outside a shape still change; the box carries this margin twice
        # so that the pixels it writes back are blurred exactly as in a full frame.
        self._reach = int(math.ceil(4 * self.blur_sigma)) + 1 if self.blur_sigma > 0 else 0

    def _blur(self, image: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(image, (0, 0), self.blur_sigma) if self.blur_sigma > 0 else image

    def _polygons(self, centres_xy, radii, z: float) -> list[np.ndarray]:
        """Pixel outlines (96, 2) of circles on the plane at height ``z``, in one projection."""
        centres, radii = np.asarray(centres_xy, dtype=float).reshape(-1, 2), np.asarray(radii, dtype=float)
        xs = centres[:, :1] + radii.reshape(-1, 1) * self._circle[0]
        ys = centres[:, 1:] + radii.reshape(-1, 1) * self._circle[1]
        pixels = self.model.project(np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)]))
        return list(pixels.reshape(len(centres), _CIRCLE_POINTS, 2))

    @staticmethod
    def _fill(canvas: np.ndarray, pixels: np.ndarray, level: int) -> None:
        fixed = np.round(pixels * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(canvas, [fixed], int(level), lineType=cv2.LINE_AA, shift=_SHIFT)

    def _marker_corners(self, pose) -> np.ndarray:
        """Pixels (4, 2) of the ArUco marker's corners (top-left, top-right, bottom-right, bottom-left)."""
        x, y, theta = pose
        half = self.robot.marker_size / 2
        c, s = math.cos(theta), math.sin(theta)
        # Its top edge points along the heading, so corner 0 → 1 is the robot's +x direction.
        local = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
        world = np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1],
                                 np.full(4, self.robot.plate_height)])
        return self.model.project(world)

    def _draw_marker(self, canvas: np.ndarray, corners: np.ndarray) -> None:
        look = self.robot
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        side = 120
        marker = cv2.aruco.generateImageMarker(dictionary, look.marker_id, side)
        source = np.array([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]], dtype=np.float32)
        warp = cv2.getPerspectiveTransform(source, corners.astype(np.float32))
        levels = np.where(marker > 127, look.white, look.black).astype(np.uint8)
        size = (canvas.shape[1], canvas.shape[0])
        warped = cv2.warpPerspective(levels, warp, size, flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpPerspective(np.full_like(levels, 255), warp, size, flags=cv2.INTER_LINEAR,
                                   borderValue=0).astype(np.float32) / 255.0
        canvas[:] = canvas * (1 - mask) + warped * mask

    def _expose(self, shapes: list[tuple[np.ndarray, int]], marker: np.ndarray | None = None) -> np.ndarray:
        """Draw ``shapes`` (pixels, grey level) and the marker (its corner pixels) on the floor, light, blur, noise.

        Only the box around the shapes is drawn and blurred; the rest of the frame is the precomputed floor.
        """
        h, w = self.model.height, self.model.width
        offset = int(self._rng.integers(0, self._noise.size - h * w + 1))
        noise = self._noise[offset:offset + h * w].reshape(h, w)
        frame = cv2.addWeighted(self._floor, 1.0, noise, 1.0, 0.0, dtype=cv2.CV_8U)
        if not shapes:
            return frame
        pixels = np.concatenate([p for p, _ in shapes])
        # The box the shapes can change (one reach), read with a second reach of context for the blur.
        pad = 2 * self._reach + 2
        x0, y0 = (max(int(v), 0) for v in np.floor(pixels.min(axis=0)) - pad)
        x1, y1 = (min(int(v), n) for v, n in zip(np.ceil(pixels.max(axis=0)) + pad + 1, (w, h)))
        if x0 >= x1 or y0 >= y1:
            return frame  # the robot is out of view
        canvas = self._ground[y0:y1, x0:x1].copy()
        origin = np.array([x0, y0], dtype=float)
        for points, level in shapes:
            self._fill(canvas, points - origin, level)
        if marker is not None:
            self._draw_marker(canvas, marker - origin)
        canvas = self._blur(canvas * self._light[y0:y1, x0:x1])
        # Write back only pixels at least one reach from a cut edge of the box (a frame edge is no cut).
        r = self._reach
        i0, j0 = (0 if y0 == 0 else r), (0 if x0 == 0 else r)
        i1, j1 = (y1 - y0) - (0 if y1 == h else r), (x1 - x0) - (0 if x1 == w else r)
        frame[y0 + i0:y0 + i1, x0 + j0:x0 + j1] = cv2.addWeighted(
            canvas[i0:i1, j0:j1], 1.0, noise[y0 + i0:y0 + i1, x0 + j0:x0 + j1], 1.0, 0.0, dtype=cv2.CV_8U)
        return frame

    def render(self, pose, hide_dot: bool = False) -> np.ndarray:
        """A uint8 frame (height × width) of the robot at ``pose`` = (x, y, θ); ``hide_dot`` covers the small dot."""
        look = self.robot
        x, y, theta = (float(v) for v in pose)
        if look.marking is not Marking.DOTS:
            plate = self._polygons([(x, y)], [look.diameter / 2], look.plate_height)
            return self._expose([(plate[0], look.white)], self._marker_corners((x, y, theta)))
        heading = np.array([math.cos(theta), math.sin(theta)])
        centres = [(x, y), np.array([x, y]) + look.dot_offset * heading, np.array([x, y]) - look.dot_offset * heading]
        radii = [look.diameter / 2, look.big_dot_radius, look.small_dot_radius]
        count = 2 if hide_dot else 3
        outlines = self._polygons(centres[:count], radii[:count], look.plate_height)
        return self._expose(list(zip(outlines, [look.white, look.black, look.black])))

    def render_points(self, points_xy, radius: float = 0.004) -> np.ndarray:
        """A calibration frame: white discs on the floor (z = 0) at the given points."""
        centres = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        outlines = self._polygons(centres, np.full(len(centres), radius), 0.0) if len(centres) else []
        return self._expose([(outline, self.robot.white) for outline in outlines])
