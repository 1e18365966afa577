"""The camera: a COLMAP sensor (lens model + parameters) with a pose, and the one place that
knows how COLMAP's pixel coordinates relate to OpenCV's.

**Pixel conventions.** Two continuous pixel coordinate systems are in use:

- *COLMAP* (``uv``, what the manifest's intrinsics, ``K`` and registration speak): the
  image spans [0, W] × [0, H]; the centre of pixel (row r, column c) is (c + 0.5, r + 0.5).
- *Index* (``xy``, OpenCV's and numpy's): the centre of pixel (r, c) is (c, r), so bilinear
  sampling of an (H, W) array at (x, y) reads ``a[y, x]``. OpenCV's intrinsics are ``K``
  with ``cx − 0.5, cy − 0.5`` (:func:`colmap_to_opencv`).

They differ by :data:`PIXEL_CENTRE`; :func:`index_from_pixel` / :func:`pixel_from_index`
convert. **Lens models.** The COLMAP models whose distortion is OpenCV's Brown–Conrady /
rational model (:data:`OPENCV_DISTORTION`) are projected with ``cv2.projectPoints`` and
unprojected with ``cv2.undistortPoints`` iterated to convergence; distortion-free ones in closed form. The other
COLMAP models (fisheyes, FOV, thin prism) are refused (:func:`camera_model_problem`): the
manifest answers 422 for them, so they never reach a :class:`Camera`.

OpenCV is imported on first use: the manifest (loaded by the API process) imports the lens
tables from here. The numba twin of :meth:`Camera.project` used by the stereo sweep is
``acquisition.registration.mvs._project``, fed by :meth:`Camera.kernel_intrinsics`; a test
holds them equal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

#: Offset of a pixel's centre from its corner in COLMAP coordinates (COLMAP − index).
PIXEL_CENTRE = 0.5

#: COLMAP camera models and their parameter names (order as in COLMAP's ``models.h``).
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "FULL_OPENCV": (
        "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
    ),
    "FOV": ("fx", "fy", "cx", "cy", "omega"),
    "SIMPLE_RADIAL_FISHEYE": ("f", "cx", "cy", "k"),
    "RADIAL_FISHEYE": ("f", "cx", "cy", "k1", "k2"),
    "THIN_PRISM_FISHEYE": (
        "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1",
    ),
}
#: The camera models the projection path handles (OpenCV's pinhole camera with its
#: Brown–Conrady / rational distortion, used by registration, stereo and extraction), each
#: with the COLMAP params that form OpenCV's distortion vector (k1, k2, p1, p2[, k3, k4,
#: k5, k6]; zero-padded to four). The other COLMAP models (OPENCV_FISHEYE, FOV,
#: SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE, THIN_PRISM_FISHEYE) have no counterpart there and
#: are refused: projecting them as a pinhole would silently put samples at wrong pixels.
OPENCV_DISTORTION: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": (),
    "PINHOLE": (),
    "SIMPLE_RADIAL": ("k",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}

#: The undistortion's stopping rule: at most this many iterations, or a step this
#: small (normalised coordinates).
_UNDISTORT_ITERATIONS, _UNDISTORT_EPS = 50, 1e-12


def camera_model_problem(model: str) -> str | None:
    """Why ``model`` cannot be projected (None if it can)."""
    if model in OPENCV_DISTORTION:
        return None
    supported = ", ".join(OPENCV_DISTORTION)
    if model in CAMERA_MODELS:
        return (f"camera model {model} is not supported: registration and extraction project "
                f"with OpenCV's pinhole model and its radial-tangential distortion, which has "
                f"no {model}; supported: {supported} (undistort the images, or calibrate the "
                "lens with OPENCV or FULL_OPENCV)")
    return f"unknown camera model {model!r}; supported: {supported}"


def _named(model: str, params: ArrayLike) -> dict[str, float]:
    names = CAMERA_MODELS[model]
    return dict(zip(names, np.asarray(params, dtype=np.float64).ravel().tolist(), strict=True))


def intrinsics(model: str, params: ArrayLike) -> F64:
    """3×3 ``K`` of COLMAP ``model`` with ``params`` (COLMAP convention: pixel centres at
    +0.5). KeyError for an unknown model, ValueError for a wrong parameter count."""
    p = _named(model, params)
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    return np.array([[fx, 0.0, p["cx"]], [0.0, fy, p["cy"]], [0.0, 0.0, 1.0]])


def opencv_distortion(model: str, params: ArrayLike) -> F64:
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3…]) of COLMAP ``model``;
    ValueError (saying why) for a model the OpenCV path cannot project."""
    problem = camera_model_problem(model)
    if problem is not None:
        raise ValueError(problem)
    p = _named(model, params)
    d = [p[k] for k in OPENCV_DISTORTION[model]]
    return np.array(d + [0.0] * (4 - len(d)), dtype=np.float64)


def colmap_to_opencv(k: ArrayLike) -> F64:
    """OpenCV's intrinsics (principal point in index coordinates) from COLMAP's ``K``."""
    k_cv = np.array(k, dtype=np.float64)
    k_cv[:2, 2] -= PIXEL_CENTRE
    return k_cv


def index_from_pixel(uv: ArrayLike) -> F64:
    """COLMAP pixel coordinates (…, 2) → index coordinates (pixel (r, c)'s centre at (c, r))."""
    return np.asarray(uv, dtype=np.float64) - PIXEL_CENTRE


def pixel_from_index(xy: ArrayLike) -> F64:
    """Index coordinates (…, 2) → COLMAP pixel coordinates."""
    return np.asarray(xy, dtype=np.float64) + PIXEL_CENTRE


def pixel_centres(rows: ArrayLike, cols: ArrayLike) -> F64:
    """COLMAP coordinates (N, 2) of the centres of pixels (rows[i], cols[i])."""
    r = np.asarray(rows, dtype=np.float64).ravel()
    c = np.asarray(cols, dtype=np.float64).ravel()
    return np.stack([c + PIXEL_CENTRE, r + PIXEL_CENTRE], axis=1)


def subpixel_offsets(n: int) -> F64:
    """(n,) offsets within a pixel of ``n`` stratified samples per axis: ``(i + ½) / n``
    (one sample: the centre, ``PIXEL_CENTRE``)."""
    return (np.arange(n, dtype=np.float64) + PIXEL_CENTRE) / n


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with OpenCV distortion and a pose.

    ``K`` in the COLMAP convention, ``distortion`` OpenCV's (k1, k2, p1, p2[, k3…k6]),
    ``cam_from_world`` 3×4 (world → camera; x right, y down, z forward), image size in
    pixels. Build one from a sensor with :meth:`from_sensor`."""

    K: F64
    distortion: F64
    cam_from_world: F64 = field(default_factory=lambda: np.eye(3, 4))
    width: int = 0
    height: int = 0

    @classmethod
    def from_sensor(cls, model: str, params: ArrayLike, width: int, height: int,
                    cam_from_world: ArrayLike | None = None, *, name: str | None = None
                    ) -> Camera:
        """The camera of a COLMAP sensor; ValueError naming the sensor (``name``) and the
        problem for a lens model the OpenCV path cannot project."""
        problem = camera_model_problem(model)
        if problem is not None:
            raise ValueError(problem if name is None else f"sensor {name!r}: {problem}")
        pose = np.eye(3, 4) if cam_from_world is None else np.asarray(cam_from_world,
                                                                      dtype=np.float64)
        return cls(intrinsics(model, params), opencv_distortion(model, params), pose,
                   int(width), int(height))

    # ---- intrinsics
    @cached_property
    def K_cv(self) -> F64:
        """OpenCV's intrinsics (principal point in index coordinates)."""
        return colmap_to_opencv(self.K)

    @cached_property
    def dist(self) -> F64:
        return np.asarray(self.distortion, dtype=np.float64).ravel()

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist != 0))

    @property
    def focal(self) -> float:
        """Mean focal length (pixels)."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def kernel_intrinsics(self) -> tuple[F64, F64]:
        """(fx, fy, cx, cy) in COLMAP coordinates and the OpenCV distortion padded to
        (k1, k2, p1, p2, k3, k4, k5, k6, distorted flag): the arguments of the numba twin
        ``acquisition.registration.mvs._project``."""
        kv = np.array([self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]])
        d = np.zeros(9)
        d[:min(8, self.dist.size)] = self.dist[:8]
        d[8] = float(np.any(d[:8] != 0))
        return kv, d

    @cached_property
    def max_radius2(self) -> float:
        """Squared normalised radius (x² + y², z = 1) beyond which no ray reaches the image
        (the border's largest, +20 %): past it ``projectPoints`` may fold back inside.
        Infinite for a distortion-free lens."""
        if not self.distorted:
            return math.inf
        w, h = self.width, self.height
        # the image's outer edge, in index coordinates
        lo = -PIXEL_CENTRE
        xs = np.linspace(lo, w + lo, 64)
        ys = np.linspace(lo, h + lo, 64)
        border = np.concatenate([np.stack([xs, np.full_like(xs, lo)], 1),
                                 np.stack([xs, np.full_like(xs, h + lo)], 1),
                                 np.stack([np.full_like(ys, lo), ys], 1),
                                 np.stack([np.full_like(ys, w + lo), ys], 1)])
        und = self.cam_from_index(border)
        return float(np.max(np.sum(und**2, axis=1))) * 1.2

    def undistort_image(self, image: NDArray[np.floating]) -> NDArray[np.float32]:
        """``image`` (H, W[, C]) as this camera's distortion-free twin sees it: the same
        ``K`` and size, each pixel centre's pinhole ray read from the distorted image by
        bilinear interpolation (OpenCV ``remap``, index coordinates); pixels whose ray falls
        outside the image, or past :attr:`max_radius2`, are 0. The image itself when the
        lens has no distortion."""
        img = np.asarray(image, dtype=np.float32)
        if not self.distorted:
            return img
        import cv2

        h, w = img.shape[:2]
        k = self.K_cv
        cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        x = np.stack([(cols.ravel() - k[0, 2]) / k[0, 0], (rows.ravel() - k[1, 2]) / k[1, 1],
                      np.ones(h * w)], axis=1)
        src = self.index_from_cam(x)
        src[np.sum(x[:, :2] ** 2, axis=1) > self.max_radius2] = -1e6  # folds back: none
        maps = src.astype(np.float32).reshape(h, w, 2)
        out = cv2.remap(img, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.asarray(out, dtype=np.float32).reshape(img.shape)

    # ---- pose
    @property
    def centre(self) -> F64:
        """Camera centre in the world frame: −Rᵀt."""
        return -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]

    def to_cam(self, x: ArrayLike) -> F64:
        """World points (N, 3) → camera frame (N, 3)."""
        r, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return np.asarray(x, dtype=np.float64) @ r.T + t

    # ---- projection
    def index_from_cam(self, x_cam: NDArray[np.floating]) -> F64:
        """Camera-frame points (N, 3) → index coordinates (N, 2). Points at z ≤ 0 give
        finite but meaningless coordinates (test z yourself)."""
        if x_cam.shape[0] == 0:
            return np.zeros((0, 2))
        k = self.K_cv
        if not self.distorted:
            z = x_cam[:, 2].astype(np.float64)
            z = np.where(np.abs(z) > 1e-12, z, 1e-12)
            uv: F64 = np.stack([k[0, 0] * x_cam[:, 0] / z + k[0, 2],
                                k[1, 1] * x_cam[:, 1] / z + k[1, 2]], 1)
            return uv
        import cv2  # here: the manifest (API process) imports this module, not OpenCV

        xc = np.asarray(x_cam, dtype=np.float64)
        safe = np.where(xc[:, 2:3] > 1e-9, xc, np.array([0.0, 0.0, 1.0]))
        pts, _ = cv2.projectPoints(safe.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k,
                                   self.dist)
        return np.asarray(pts, dtype=np.float64).reshape(-1, 2)

    def img_from_cam(self, x_cam: NDArray[np.floating]) -> F64:
        """Camera-frame points (N, 3) → COLMAP pixel coordinates (N, 2) (pycolmap's
        ``Camera.img_from_cam``)."""
        return pixel_from_index(self.index_from_cam(x_cam))

    def project(self, x: ArrayLike) -> tuple[F64, F64]:
        """World points (N, 3) → COLMAP pixel coordinates (N, 2) and depth z (N,)."""
        xc = self.to_cam(x)
        return self.img_from_cam(xc), xc[:, 2]

    def in_image(self, uv: F64) -> NDArray[np.bool_]:
        """Whether COLMAP pixel coordinates lie on the image ([0, W) × [0, H))."""
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < self.height)

    # ---- unprojection
    def cam_from_index(self, xy: ArrayLike) -> F64:
        """Index coordinates (N, 2) → normalised camera coordinates (N, 2) (undistorted)."""
        px = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        k = self.K_cv
        if not self.distorted:
            return np.stack([(px[:, 0] - k[0, 2]) / k[0, 0], (px[:, 1] - k[1, 2]) / k[1, 1]], 1)
        import cv2

        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _UNDISTORT_ITERATIONS,
                    _UNDISTORT_EPS)
        src = px.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4: the iterating variant
            und = cv2.undistortPointsIter(src, k, self.dist, None, None, criteria)
        else:  # OpenCV 5: undistortPoints itself takes the stopping rule
            und = cv2.undistortPoints(src, k, self.dist, criteria=criteria)
        return und.reshape(-1, 2)

    def cam_from_img(self, uv: ArrayLike) -> F64:
        """COLMAP pixel coordinates (N, 2) → normalised camera coordinates (N, 2) (pycolmap's
        ``Camera.cam_from_img``)."""
        return self.cam_from_index(index_from_pixel(uv))

    def pixel_grid(self, step: int = 1, offset: Sequence[float] = (PIXEL_CENTRE,
                                                                     PIXEL_CENTRE)) -> F64:
        """COLMAP coordinates (N, 2), row-major, of every ``step``-th pixel's point at
        ``offset`` (x, y) from its corner (default: its centre)."""
        cols, rows = np.meshgrid(np.arange(0, self.width, step, dtype=np.float64),
                                 np.arange(0, self.height, step, dtype=np.float64))
        return np.stack([cols.ravel() + offset[0], rows.ravel() + offset[1]], axis=1)

    def cam_rays(self, uv: ArrayLike | None = None) -> F64:
        """Unit camera-frame directions (N, 3) through COLMAP pixel coordinates ``uv``
        (default: every pixel centre, row-major)."""
        xy = self.cam_from_img(self.pixel_grid() if uv is None else uv)
        d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d

    @cached_property
    def pixel_cam_rays(self) -> F32:
        """:meth:`cam_rays` of every pixel centre as float32, computed once."""
        return self.cam_rays().astype(np.float32)

    def rays(self, uv: ArrayLike | None = None) -> tuple[F64, F64]:
        """World ray origins and unit directions (N, 3) through COLMAP pixel coordinates
        ``uv`` (default: every pixel centre, row-major)."""
        d = self.cam_rays(uv) @ self.cam_from_world[:, :3]  # Rᵀ d for each row
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.centre, d.shape).copy(), d
