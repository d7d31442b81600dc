"""The RGB camera: one fixed rig for every arm, rendered by PyBullet's CPU tiny renderer.

The camera stands across the table and looks down at the workspace, facing the robot, with a
narrow field of view: the arm's base is in view but the arm at its home pose does not cover the
workspace. Camera-pose and lighting jitter are optional and drawn from the scene's seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from bera.sim import _quiet  # noqa: F401  (silences the pybullet banner)
import pybullet as pb

#: Segmentation buffers carry ``object_id + ((link_index + 1) << 24)``: keep the low bits.
OBJECT_ID_MASK = (1 << 24) - 1

#: Amplitudes of ``--camera-jitter`` (``bera data generate`` and ``bera eval``): eye and target
#: move by up to this many metres, the field of view changes by up to this many degrees.
POSE_JITTER_M = 0.02
FOV_JITTER_DEG = 1.5
#: Largest amplitudes ``bera eval`` accepts (a sanity bound against unit mistakes, e.g. centimetres).
MAX_POSE_JITTER_M = 0.10
MAX_FOV_JITTER_DEG = 10.0


@dataclass(frozen=True)
class CameraConfig:
    """Camera rig.

    Args:
        width: image width in pixels.
        height: image height in pixels.
        eye: camera position (metres, world frame).
        target: point the camera looks at.
        fov: vertical field of view in degrees.
        pose_jitter: max displacement of eye and target (metres), drawn per scene; 0 = off.
        fov_jitter: max field-of-view change (degrees); 0 = off.
        light_jitter: if True, light direction and shading coefficients vary per scene.
        shadows: cast shadows (doubles the tiny renderer's cost per frame).
    """

    width: int = 128
    height: int = 128
    eye: tuple[float, float, float] = (1.05, 0.0, 0.75)
    target: tuple[float, float, float] = (0.56, 0.0, 0.0)
    fov: float = 44.0
    near: float = 0.05
    far: float = 3.0
    pose_jitter: float = 0.0
    fov_jitter: float = 0.0
    light_jitter: bool = False
    shadows: bool = False

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or not 16 <= v <= 1024:
                raise ValueError(f"camera {name} must be an integer in [16, 1024], got {v!r}")
        if not 5.0 <= self.fov <= 120.0:
            raise ValueError(f"camera fov must be in [5, 120] degrees, got {self.fov}")
        if self.pose_jitter < 0 or self.fov_jitter < 0:
            raise ValueError("camera jitter amplitudes must be >= 0")
        if not 0 < self.near < self.far:
            raise ValueError(f"camera needs 0 < near < far, got near={self.near}, far={self.far}")


@dataclass(frozen=True)
class Lighting:
    """Tiny-renderer light parameters."""

    direction: tuple[float, float, float] = (0.6, 0.3, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.45
    specular: float = 0.05


def sample_view(config: CameraConfig, rng: np.random.Generator) -> tuple[CameraConfig, Lighting]:
    """Apply the configured jitter for one scene (no jitter: the config itself)."""
    cam = config
    if config.pose_jitter > 0 or config.fov_jitter > 0:
        j = config.pose_jitter
        cam = replace(
            config,
            eye=tuple(np.add(config.eye, rng.uniform(-j, j, 3)).tolist()),
            target=tuple(np.add(config.target, rng.uniform(-j / 2, j / 2, 3)).tolist()),
            fov=float(config.fov + rng.uniform(-config.fov_jitter, config.fov_jitter)),
        )
    light = Lighting()
    if config.light_jitter:
        light = Lighting(
            direction=(float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), 1.0),
            ambient=float(rng.uniform(0.45, 0.65)),
            diffuse=float(rng.uniform(0.35, 0.55)),
            specular=float(rng.uniform(0.0, 0.1)),
        )
    return cam, light


class Camera:
    """Renders RGB + segmentation and projects world points to pixels."""

    def __init__(self, config: CameraConfig, lighting: Lighting | None = None):
        self.config = config
        self.lighting = lighting or Lighting()
        self.view = pb.computeViewMatrix(config.eye, config.target, [0, 0, 1])
        self.proj = pb.computeProjectionMatrixFOV(
            config.fov, config.width / config.height, config.near, config.far
        )
        # Column-major 4x4 matrices from PyBullet -> row-major numpy.
        self._view = np.asarray(self.view).reshape(4, 4).T
        self._proj = np.asarray(self.proj).reshape(4, 4).T

    def render(self, client) -> tuple[np.ndarray, np.ndarray]:
        """Draw the scene.

        Returns:
            rgb: (H, W, 3) uint8.
            seg: (H, W) int32 object ids (-1 = background).
        """
        c, lt = self.config, self.lighting
        _, _, rgba, _, seg = client.getCameraImage(
            c.width, c.height, self.view, self.proj,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            lightDirection=list(lt.direction),
            lightAmbientCoeff=lt.ambient,
            lightDiffuseCoeff=lt.diffuse,
            lightSpecularCoeff=lt.specular,
            shadow=int(c.shadows),
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(c.height, c.width, 4)[:, :, :3].copy()
        seg = np.asarray(seg, dtype=np.int64).reshape(c.height, c.width)
        obj = np.where(seg < 0, -1, seg & OBJECT_ID_MASK).astype(np.int32)
        return rgb, obj

    def unproject_to_table(self, pixels: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Pixel coordinates (N, 2) as (column, row) -> points (N, 3) on the plane at height `z`."""
        px = np.asarray(pixels, float)
        ndc_x = px[:, 0] / self.config.width * 2 - 1
        ndc_y = 1 - px[:, 1] / self.config.height * 2
        inv = np.linalg.inv(self._proj @ self._view)
        near = np.c_[ndc_x, ndc_y, -np.ones(len(px)), np.ones(len(px))] @ inv.T
        far = np.c_[ndc_x, ndc_y, np.ones(len(px)), np.ones(len(px))] @ inv.T
        near, far = near[:, :3] / near[:, 3:], far[:, :3] / far[:, 3:]
        t = (z - near[:, 2]) / (far[:, 2] - near[:, 2])
        return near + (far - near) * t[:, None]

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> pixel coordinates (N, 2) as (column, row)."""
        pts = np.concatenate([np.asarray(points, float), np.ones((len(points), 1))], axis=1)
        clip = pts @ self._view.T @ self._proj.T
        ndc = clip[:, :3] / clip[:, 3:4]
        col = (ndc[:, 0] + 1) / 2 * self.config.width
        row = (1 - ndc[:, 1]) / 2 * self.config.height
        return np.stack([col, row], axis=1)
