"""Pinhole camera with radial distortion, and the pose of a tooth in front of it.

OpenCV conventions throughout: the camera sits at the origin looking along +z, x points right and
y down in the image; a camera-frame point (X, Y, Z) lands on pixel

    x' = X / Z, y' = Y / Z, d = 1 + k1 r^2 + k2 r^4 (r^2 = x'^2 + y'^2),
    column = fx d x' + cx, row = fy d y' + cy,

with integer pixel coordinates at pixel centres. A camera file is JSON with the fields of
``schemas/camera.json``: ``fx``, ``fy``, ``cx``, ``cy`` (pixels), ``width``, ``height`` (pixels), and
``k1``, ``k2`` (OpenCV's first two radial coefficients, 0 for none).

A :class:`Pose` maps tooth-frame points (the prior's frame, occlusal +z) into the camera frame,
``X_cam = rotation @ X_tooth + translation``. :func:`occlusal_pose` builds the poses an intra-oral
image has: the occlusal axis towards the camera, turned in the image plane, tilted a little, the
tooth anywhere in the frame at a working distance.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

CAMERA_FIELDS = ("fx", "fy", "cx", "cy", "width", "height", "k1", "k2")
# Fixed-point iterations that undo the radial distortion (as OpenCV's undistortPoints does).
UNDISTORT_ITERATIONS = 20
# Tooth frame -> camera frame for a tooth seen straight down its occlusal axis: tooth x stays x,
# tooth +z (occlusal) points back at the camera (-z), so tooth y is image-up (-y).
OCCLUSAL_VIEW = np.diag([1.0, -1.0, -1.0])


class CameraFileError(ValueError):
    """A camera or pose file that cannot be read or lacks a field (a one-line message)."""


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels and OpenCV radial distortion (see the module docstring)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (rows, columns)."""
        return int(self.height), int(self.width)

    @property
    def focal(self) -> float:
        """Mean focal length sqrt(fx fy) in pixels (the seed's single f)."""
        return float(np.sqrt(self.fx * self.fy))

    def to_dict(self) -> dict:
        return asdict(self)

    def scaled(self, factor: int) -> "Camera":
        """The same camera for an image ``factor`` times larger in each direction.

        Pixel centres keep their meaning: pixel c of this camera covers pixels
        ``factor * c .. factor * c + factor - 1`` of the scaled one (``cx' = factor (cx + 1/2) - 1/2``).
        """
        factor = int(factor)
        if factor < 1:
            raise ValueError(f"factor: must be an int >= 1, got {factor}")
        return Camera(self.fx * factor, self.fy * factor, factor * (self.cx + 0.5) - 0.5,
                      factor * (self.cy + 0.5) - 0.5, self.width * factor, self.height * factor,
                      self.k1, self.k2)

    def with_focal_scale(self, scale: float) -> "Camera":
        """fx and fy multiplied by ``scale`` (a calibration that is off by a factor)."""
        return Camera(self.fx * scale, self.fy * scale, self.cx, self.cy, self.width, self.height,
                      self.k1, self.k2)

    def _distortion(self, r2):
        return 1.0 + self.k1 * r2 + self.k2 * r2 * r2

    def project(self, points) -> np.ndarray:
        """Pixel coordinates (column, row) of camera-frame points (..., 3); NaN behind the camera."""
        points = np.asarray(points, dtype=np.float64)
        z = points[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = points[..., 0] / z, points[..., 1] / z
        d = self._distortion(x * x + y * y)
        pixels = np.stack([self.fx * d * x + self.cx, self.fy * d * y + self.cy], axis=-1)
        pixels[~(z > 0)] = np.nan
        return pixels

    def normalized(self, pixels) -> np.ndarray:
        """Undistorted normalised coordinates (X/Z, Y/Z) of pixel coordinates (..., 2)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        xd = (pixels[..., 0] - self.cx) / self.fx
        yd = (pixels[..., 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        if self.k1 or self.k2:
            for _ in range(UNDISTORT_ITERATIONS):
                d = self._distortion(x * x + y * y)
                x, y = xd / d, yd / d
        return np.stack([x, y], axis=-1)

    def rays(self, pixels=None) -> np.ndarray:
        """Unit viewing directions through pixel coordinates (..., 2); default all pixel centres (rows, cols, 3)."""
        if pixels is None:
            columns, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
            pixels = np.stack([columns, rows], axis=-1)
        xy = self.normalized(pixels)
        directions = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Pose:
    """Rigid map from the tooth frame into the camera frame: ``X_cam = rotation @ X + translation``."""

    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points) -> np.ndarray:
        """Tooth-frame points (..., 3) in the camera frame."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def apply_inverse(self, points) -> np.ndarray:
        """Camera-frame points (..., 3) in the tooth frame."""
        return (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation

    def matrix(self) -> np.ndarray:
        """The (4, 4) homogeneous matrix."""
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = self.rotation, self.translation
        return matrix

    def perturbed(self, rotation_vector, translation_offset, pivot=(0.0, 0.0, 0.0)) -> "Pose":
        """This pose turned by a rotation vector (rad, camera frame) about the camera-frame point
        ``pivot``, then shifted by ``translation_offset`` (mm, camera frame)."""
        turn = Rotation.from_rotvec(np.asarray(rotation_vector, dtype=np.float64)).as_matrix()
        pivot = np.asarray(pivot, dtype=np.float64)
        return Pose(turn @ self.rotation, turn @ (self.translation - pivot) + pivot
                    + np.asarray(translation_offset, dtype=np.float64))

    def to_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation_mm": self.translation.tolist()}


def occlusal_pose(distance_mm, in_plane_deg=0.0, tilt_deg=(0.0, 0.0), shift_mm=(0.0, 0.0),
                  target=(0.0, 0.0, 0.0)) -> Pose:
    """The pose of a tooth seen along its occlusal axis.

    Parameters
    ----------
    distance_mm : float
        Working distance: depth (camera z, mm) at which the tooth-frame point ``target`` lies.
    in_plane_deg : float
        Turn about the optical axis (degrees, image x towards image y).
    tilt_deg : (float, float)
        Tilts of the occlusal axis about the camera x and y axes (degrees), applied before the turn.
    shift_mm : (float, float)
        Camera-frame x, y of ``target`` (mm); (0, 0) puts it on the optical axis.
    target : 3-vector
        The tooth-frame point placed at ``(shift_mm, distance_mm)``.
    """
    tilt = Rotation.from_euler("xy", np.asarray(tilt_deg, dtype=np.float64), degrees=True).as_matrix()
    turn = Rotation.from_euler("z", float(in_plane_deg), degrees=True).as_matrix()
    rotation = turn @ tilt @ OCCLUSAL_VIEW
    placed = np.array([shift_mm[0], shift_mm[1], distance_mm], dtype=np.float64)
    return Pose(rotation, placed - rotation @ np.asarray(target, dtype=np.float64))


def in_plane_deg(pose: Pose) -> float:
    """The turn about the optical axis (degrees, in (-180, 180]) of a pose seen along the occlusal
    axis: :func:`occlusal_pose`'s ``in_plane_deg`` (exactly without tilt, nearly with a small one)."""
    view = pose.rotation @ OCCLUSAL_VIEW.T
    return float(np.rad2deg(np.arctan2(view[1, 0], view[0, 0])))


def turn_between_deg(a: float, b: float) -> float:
    """The turn (degrees, 0-180) between two in-plane angles given in degrees."""
    return float(abs((a - b + 180.0) % 360.0 - 180.0))


def _read_json(path, what: str) -> dict:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CameraFileError(f"{path}: cannot read the {what} file ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise CameraFileError(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise CameraFileError(f"{path}: a {what} file holds one JSON object, got {type(data).__name__}")
    return data


def camera_from_dict(data: dict, source="camera") -> Camera:
    """A :class:`Camera` from a dict following ``schemas/camera.json``; one-line errors name the field."""
    import jsonschema

    from dentdb import schemas

    missing = [name for name in CAMERA_FIELDS if name not in data]
    if missing:
        raise CameraFileError(f"{source}: missing field{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(missing)} (a camera file has {', '.join(CAMERA_FIELDS)})")
    error = jsonschema.exceptions.best_match(jsonschema.Draft202012Validator(schemas.load("camera")).iter_errors(data))
    if error is not None:
        where = ".".join(str(p) for p in error.absolute_path) or "camera"
        raise CameraFileError(f"{source}: field {where}: {error.message}")
    return Camera(**{name: data[name] for name in CAMERA_FIELDS})


def load_camera(path) -> Camera:
    """Read a camera JSON file (``schemas/camera.json``)."""
    return camera_from_dict(_read_json(path, "camera"), source=str(path))


def pose_from_dict(data: dict, source="pose") -> Pose:
    """A :class:`Pose` from ``{"rotation": 3x3, "translation_mm": [x, y, z]}`` or the arguments of
    :func:`occlusal_pose` (``{"distance_mm": D, "in_plane_deg": ..., "tilt_deg": [..], "shift_mm": [..],
    "target": [..]}``, all but ``distance_mm`` optional)."""
    try:
        if "rotation" in data:
            rotation = np.asarray(data["rotation"], dtype=np.float64)
            translation = np.asarray(data["translation_mm"], dtype=np.float64)
            if rotation.shape != (3, 3) or translation.shape != (3,):
                raise ValueError("rotation must be 3 x 3 and translation_mm 3 numbers")
            if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
                raise ValueError("rotation is not a proper rotation matrix")
            return Pose(rotation, translation)
        if "distance_mm" not in data:
            raise ValueError("missing field distance_mm (or rotation and translation_mm)")
        known = ("distance_mm", "in_plane_deg", "tilt_deg", "shift_mm", "target")
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown field {unknown[0]} (fields: {', '.join(known)})")
        return occlusal_pose(**{key: data[key] for key in known if key in data})
    except KeyError as exc:
        raise CameraFileError(f"{source}: missing field {exc.args[0]}") from None
    except (ValueError, TypeError, IndexError) as exc:
        raise CameraFileError(f"{source}: {exc}") from None


def load_pose(path) -> Pose:
    """Read a pose JSON file (see :func:`pose_from_dict`)."""
    return pose_from_dict(_read_json(path, "pose"), source=str(path))
