"""Pinhole camera models: the RealSense D435 colour optics and intrinsics of rendered images."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera (OpenCV convention, pixels, principal point from the top-left corner).

    ``fx, fy`` are focal lengths in pixels, ``cx, cy`` the principal point in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> NDArray[np.float64]:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view in degrees (for a centred principal point)."""
        return float(np.degrees(2 * np.arctan(self.height / (2 * self.fy))))

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """Intrinsics of the same frustum sampled at another resolution."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def matches(self, other: "CameraIntrinsics", tol_px: float = 1e-3) -> bool:
        """Same size and focal lengths / principal point within ``tol_px`` pixels."""
        return (self.width, self.height) == (other.width, other.height) and bool(np.allclose(
            [self.fx, self.fy, self.cx, self.cy], [other.fx, other.fy, other.cx, other.cy], rtol=0.0, atol=tol_px))

    def project(self, points_cam: NDArray[np.float64]) -> NDArray[np.float64]:
        """Project ``(N, 3)`` OpenCV camera-frame points to ``(N, 2)`` pixel coordinates."""
        p = np.asarray(points_cam, dtype=float)
        z = p[:, 2]
        return np.column_stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy])

    def backproject(self, depth: NDArray[np.floating]) -> NDArray[np.float64]:
        """``(H, W)`` depth in metres -> ``(H, W, 3)`` camera-frame points (pixel centres)."""
        h, w = depth.shape
        u = np.arange(w) + 0.5
        v = np.arange(h) + 0.5
        x = (u[None, :] - self.cx) / self.fx * depth
        y = (v[:, None] - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=-1)

    def as_array(self) -> NDArray[np.float32]:
        """``[fx, fy, cx, cy, width, height]`` for gymnasium observations."""
        return np.array([self.fx, self.fy, self.cx, self.cy, self.width, self.height], dtype=np.float32)


#: Intel RealSense D435 colour stream at 640x480 (typical factory calibration: fx = fy ~ 615.6 px,
#: principal point within a few pixels of the centre; HFOV 54.9 deg, VFOV 42.6 deg at this mode).
D435_COLOR_640x480 = CameraIntrinsics(width=640, height=480, fx=615.6, fy=615.6, cx=320.0, cy=240.0)

#: The largest image (width, height) the envs render: the D435's largest depth mode, 1280x720.
MAX_IMAGE_SIZE = (1280, 720)

#: Aspect ratios (width / height) of D435 colour modes that read the sensor's full height and
#: crop its width: from the 4:3 modes (640x480) to the native 16:9 ones (1280x720, 848x480).
D435_ASPECT_RANGE = (4.0 / 3.0, 16.0 / 9.0)


def d435_intrinsics(width: int, height: int) -> CameraIntrinsics:
    """Intrinsics of the D435 colour stream (depth registered to it) at ``width x height``.

    The rule, for a size with an aspect ratio ``width / height`` between 4:3 and 16:9
    (:data:`D435_ASPECT_RANGE`; every D435 mode up to 1280x720, e.g. 640x480, 848x480,
    1280x720): the colour sensor keeps its vertical field of view (42.6 deg) in every mode
    and shows more or less of its width, so ``fx = fy = 615.6 * height / 480`` with the
    principal point at the image centre. At 4:3 this is :data:`D435_COLOR_640x480` scaled
    with the width (640x480 gives exactly 615.6 px, 320x240 307.8 px); at 16:9 it is the
    D435's 16:9 colour intrinsics (1280x720: 923.4 px, 69.4 x 42.6 deg, the datasheet's
    69 x 42 deg RGB field of view; 848x480: 615.6 px, 69.1 deg wide).

    Any other aspect ratio (e.g. a square 224x224 policy image) samples the 640x480 frustum
    at that size, with non-square pixels, as an image resized from a 640x480 frame:
    ``D435_COLOR_640x480.scaled(width, height)``.

    The depth imager's own field of view (87 x 58 deg at 1280x720) is not the image's: the
    observations are depth aligned to colour, and :mod:`activepose_envs.depth_noise` models
    the native depth stream separately (``depth_fx_px``).
    """
    w, h = validate_image_size((width, height), "d435_intrinsics size", max_size=None)
    base = D435_COLOR_640x480
    lo, hi = D435_ASPECT_RANGE
    if lo - 1e-9 <= w / h <= hi + 1e-9:
        f = base.fy * h / base.height
        return CameraIntrinsics(w, h, f, f, w / 2.0, h / 2.0)
    return base.scaled(w, h)


def validate_image_size(
    size: object, name: str = "image_size", max_size: tuple[int, int] | None = MAX_IMAGE_SIZE
) -> tuple[int, int]:
    """``size`` as a ``(width, height)`` pair of Python ints, or a ``ValueError`` saying what is allowed.

    Accepts a tuple, list or 1-D array of two integers (Python or NumPy; not bools, floats or
    strings), each at least 1 and at most ``max_size`` (default :data:`MAX_IMAGE_SIZE`,
    1280x720; ``None``: no upper bound).
    """
    if max_size is None:
        allowed = "two integers (width, height), each >= 1"
    else:
        allowed = (f"two integers (width, height) with 1 <= width <= {max_size[0]} and 1 <= height <= "
                   f"{max_size[1]} (up to the D435's {max_size[0]}x{max_size[1]} mode; e.g. (640, 480), (848, 480), "
                   f"({max_size[0]}, {max_size[1]}))")
    if isinstance(size, (str, bytes)) or not isinstance(size, (tuple, list, np.ndarray)):
        raise ValueError(f"{name} must be {allowed}; got {size!r}")
    items = list(np.asarray(size, dtype=object).ravel()) if isinstance(size, np.ndarray) else list(size)
    if (isinstance(size, np.ndarray) and size.ndim != 1) or len(items) != 2:
        raise ValueError(f"{name} must be {allowed}; got {len(items)} value(s): {size!r}")
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in items):
        raise ValueError(f"{name} must be {allowed}; got non-integer values {size!r}")
    w, h = int(items[0]), int(items[1])
    if w < 1 or h < 1 or (max_size is not None and (w > max_size[0] or h > max_size[1])):
        raise ValueError(f"{name} must be {allowed}; got {w}x{h}")
    return w, h


#: Sensor size (metres) used to express D435 intrinsics in MJCF (`sensor_size` + `focal_pixel`).
#: Only the ratio to the resolution matters to MuJoCo; 1.4 um pixels x 640x480 (OV2740-class).
D435_SENSOR_SIZE = (3.896e-3, 2.9e-3)


#: Direction of MuJoCo's principal-point offset in OpenCV pixel axes (measured by
#: tests/test_rendering.py::test_principal_point_offset).
PRINCIPAL_SIGN = (-1.0, -1.0)


def mujoco_camera_fields(K: CameraIntrinsics) -> tuple[list[float], list[float]]:
    """``(cam_sensorsize, cam_intrinsic)`` model values that make a MuJoCo camera render ``K``.

    A sensor of ``width x height`` units of one pixel each: focal lengths and principal-point
    offsets are then in pixels (the inverse of :func:`camera_intrinsics`).
    """
    return ([float(K.width), float(K.height)],
            [K.fx, K.fy, (K.cx - K.width / 2.0) / PRINCIPAL_SIGN[0], (K.cy - K.height / 2.0) / PRINCIPAL_SIGN[1]])


def camera_intrinsics(model: mujoco.MjModel, camera: int | str, width: int, height: int) -> CameraIntrinsics:
    """Intrinsics of an image of ``width x height`` rendered from a MuJoCo camera.

    Mirrors MuJoCo's frustum computation: cameras with a ``sensorsize`` use their focal
    length and principal point (so a resolution with another aspect ratio has non-square
    pixels); others use ``fovy`` with square pixels and a centred principal point.
    """
    cam_id = camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0 or cam_id >= model.ncam:
        raise ValueError(f"camera {camera!r} does not exist in the model")
    sensor = model.cam_sensorsize[cam_id]
    if sensor[0] > 0 and sensor[1] > 0:
        # cam_intrinsic = [fx, fy, px, py] in metres on the sensor; (px, py) is the principal
        # point's offset from the sensor centre.
        fxm, fym, pxm, pym = model.cam_intrinsic[cam_id]
        fx = fxm / sensor[0] * width
        fy = fym / sensor[1] * height
        cx = width / 2.0 + PRINCIPAL_SIGN[0] * pxm / sensor[0] * width
        cy = height / 2.0 + PRINCIPAL_SIGN[1] * pym / sensor[1] * height
        return CameraIntrinsics(width, height, float(fx), float(fy), float(cx), float(cy))
    fovy = np.radians(model.cam_fovy[cam_id])
    f = height / (2 * np.tan(fovy / 2))
    return CameraIntrinsics(width, height, float(f), float(f), width / 2.0, height / 2.0)
