"""The wrist camera's lens: a wide pinhole render remapped to an equidistant fisheye.

MuJoCo renders pinhole images only. A UMI wrist camera (a GoPro behind a fisheye lens) is
modelled as OpenCV's fisheye model with zero distortion coefficients, the equidistant
projection

    r = f θ,   f = (size / 2) / (fov / 2),

where θ is the angle of a ray from the optical axis and r its image distance from the
centre [px]: ``fov`` spans the image side through its centre, the corners see further
(up to what the pinhole render covers; beyond it they are black, as a fisheye's circle).
Each output pixel is looked up in a square pinhole render of vertical field of view
``render_fovy_deg`` at radius ``f_p tan θ``, ``f_p = (render_px / 2) / tan(render_fovy / 2)``
(one precomputed ``cv2.remap``). Intrinsics for OpenCV: :attr:`FisheyeLens.camera_matrix`
with ``D = 0`` in ``cv2.fisheye``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError

__all__ = ["FisheyeLens"]


@dataclass(frozen=True)
class FisheyeLens:
    """An equidistant fisheye image from a pinhole render.

    Attributes:
        size_px: Output image side [px] (the policy's 224).
        fov_deg: Field of view across the image side through its centre [deg].
        render_fovy_deg: Field of view of the square pinhole render [deg] (the MuJoCo
            camera's ``fovy``; :data:`world.gripper.CAMERA_FOVY_DEG` on the gripper).
        render_px: Side of the pinhole render [px]; 0 means ``size_px``.
    """

    size_px: int = 224
    fov_deg: float = 140.0
    render_fovy_deg: float = 140.0
    render_px: int = 0
    _maps: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 16 <= self.size_px <= 2048:
            raise ConfigError(f"size_px must be in [16, 2048], got {self.size_px}")
        if not 10 <= self.render_fovy_deg <= 170 or not 10 <= self.fov_deg <= 180:
            raise ConfigError(
                f"render_fovy_deg must be in [10, 170] and fov_deg in [10, 180], got "
                f"{self.render_fovy_deg} and {self.fov_deg}"
            )
        if self.fov_deg > self.render_fovy_deg + 1e-9:
            raise ConfigError(
                f"fov_deg {self.fov_deg} exceeds the pinhole render's {self.render_fovy_deg}: "
                "the image edges would be black"
            )
        if not self.render_px:
            object.__setattr__(self, "render_px", self.size_px)
        s, sp = self.size_px, self.render_px
        f_p = (sp / 2) / np.tan(np.radians(self.render_fovy_deg) / 2)
        c = np.arange(s) + 0.5 - s / 2
        x, y = np.meshgrid(c, c)
        theta = np.hypot(x, y) / self.focal_px
        phi = np.arctan2(y, x)
        r_p = f_p * np.tan(np.minimum(theta, np.radians(89.0)))
        map_x = (sp / 2 + r_p * np.cos(phi) - 0.5).astype(np.float32)
        map_y = (sp / 2 + r_p * np.sin(phi) - 0.5).astype(np.float32)
        outside = theta >= np.radians(89.0)
        map_x[outside] = map_y[outside] = -1.0  # black: cv2.remap's constant border
        object.__setattr__(self, "_maps", (map_x, map_y))

    @property
    def focal_px(self) -> float:
        """Equidistant focal length f [px per rad]."""
        return (self.size_px / 2) / (np.radians(self.fov_deg) / 2)

    @property
    def camera_matrix(self) -> np.ndarray:
        """OpenCV intrinsics K (3, 3) of the output image (``cv2.fisheye`` with D = 0)."""
        c = self.size_px / 2
        return np.array([[self.focal_px, 0.0, c], [0.0, self.focal_px, c], [0.0, 0.0, 1.0]])

    def remap(self, pinhole: np.ndarray) -> np.ndarray:
        """Fisheye image (size_px, size_px, C) from a (render_px, render_px, C) pinhole render."""
        import cv2

        if pinhole.shape[:2] != (self.render_px, self.render_px):
            raise ConfigError(
                f"the pinhole render must be {self.render_px}×{self.render_px}, "
                f"got {pinhole.shape[1]}×{pinhole.shape[0]}"
            )
        map_x, map_y = self._maps
        return cv2.remap(
            pinhole, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
