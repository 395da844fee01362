"""The C-arm as a pinhole camera.

World coordinates are patient LPS in mm (x towards the patient's left, y posterior, z superior).
The C-arm frame has its origin at the X-ray source, z along the central ray (source to detector),
x along image columns and y along image rows (down). Pixel ``(u, v)`` = (column, row), pixel
centres at integer coordinates, so the detector centre of a ``W x H`` image is
``((W - 1) / 2, (H - 1) / 2)``.

Angles follow the clinical convention: ``primary_deg`` > 0 is LAO (the detector swings to the
patient's left), < 0 RAO; ``secondary_deg`` > 0 is CRAN (the detector tilts towards the head),
< 0 CAUD. At (0, 0) (AP) the source is posterior, the detector anterior, and image rows run
towards the feet. Images are in the camera's own (unmirrored) frame: in AP the patient's right is
on the image's right, as seen from the source; mirror for radiological display.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.errors import InputError
from vp3d.geometry import se3

__all__ = ["Camera", "CarmView"]

Mat = NDArray[np.float64]

# C-arm axes in the world for the AP view, as columns: x -> patient right, y -> feet, z -> anterior.
_AP_AXES = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]]).T


def carm_rotation(primary_deg: float, secondary_deg: float) -> Mat:
    """World-from-C-arm rotation (3, 3): LAO/RAO ``primary_deg``, CRAN/CAUD ``secondary_deg``."""
    return (se3.rotation_z(np.radians(primary_deg)) @ se3.rotation_x(-np.radians(secondary_deg))
            @ _AP_AXES)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated C-arm view: intrinsics ``K`` (3, 3) in pixels, the extrinsic ``world_to_cam``
    (4, 4, world mm -> C-arm mm), the image size ``(width_px, height_px)``, and the pre-calibrated
    ``ct_to_world`` (4, 4; the paper's T_dsa_cb, identity when the CT defines the world)."""

    K: Mat
    world_to_cam: Mat
    size_px: tuple[int, int]
    ct_to_world: Mat = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        for name, shape in (("K", (3, 3)), ("world_to_cam", (4, 4)), ("ct_to_world", (4, 4))):
            value = np.array(getattr(self, name), dtype=np.float64)  # a copy, frozen below
            if value.shape != shape or not np.isfinite(value).all():
                raise InputError(f"must be a finite {shape} matrix", field=name)
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        w, h = (int(s) for s in self.size_px)
        if w <= 0 or h <= 0:
            raise InputError(f"must be positive, got {self.size_px}", field="size_px")
        object.__setattr__(self, "size_px", (w, h))

    @classmethod
    def from_carm(cls, sid_mm: float, sod_mm: float, pixel_mm: float,
                  size_px: int | tuple[int, int], primary_deg: float, secondary_deg: float,
                  isocenter_mm: ArrayLike = (0.0, 0.0, 0.0)) -> Camera:
        """The camera of a C-arm from what the C-arm reports.

        ``sid_mm``: source-to-image (detector) distance; ``sod_mm``: source-to-patient
        (isocentre) distance; ``pixel_mm``: detector pixel pitch; ``size_px``: image size (an int
        for a square image); angles as in the module docstring; ``isocenter_mm``: the rotation
        centre in world coordinates.
        """
        return CarmView(primary_deg=primary_deg, secondary_deg=secondary_deg, sid_mm=sid_mm,
                        sod_mm=sod_mm, pixel_mm=pixel_mm, size_px=size_px,
                        isocenter_mm=tuple(np.asarray(isocenter_mm, float).tolist())).camera()

    @property
    def world_to_image(self) -> Mat:
        """CT/world mm -> C-arm mm, both extrinsics combined (4, 4)."""
        return self.world_to_cam @ self.ct_to_world

    def to_cam(self, points_mm: ArrayLike) -> Mat:
        """Points (N, 3) in C-arm coordinates (mm); z is the depth along the central ray."""
        return se3.transform_points(self.world_to_image, points_mm)

    def project(self, points_mm: ArrayLike) -> Mat:
        """Pixels (N, 2) = (u, v) of world points (N, 3); points behind the source give NaN."""
        pts = np.asarray(points_mm, dtype=np.float64)
        cam = self.to_cam(pts.reshape(-1, 3))
        z = cam[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam[:, :2] / z) @ self.K[:2, :2].T + self.K[:2, 2]
        uv[z[:, 0] <= 0] = np.nan
        return uv.reshape(pts.shape[:-1] + (2,))

    def depth_mm(self, points_mm: ArrayLike) -> Mat:
        """Distance of points from the source along the central ray (mm)."""
        return self.to_cam(np.asarray(points_mm, float).reshape(-1, 3))[:, 2]

    @property
    def source_mm(self) -> Mat:
        """The X-ray source position in world coordinates (3,)."""
        return se3.inverse(self.world_to_cam)[:3, 3]

    @property
    def source_ct_mm(self) -> Mat:
        """The X-ray source position in CT coordinates (3,)."""
        return se3.inverse(self.world_to_image)[:3, 3]

    def rays(self, pixels: ArrayLike) -> Mat:
        """Unit directions (N, 3) in world coordinates from the source through pixels (N, 2)."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        d_cam = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(self.K).T
        d = d_cam @ se3.inverse(self.world_to_cam)[:3, :3].T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def in_image(self, pixels: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Which pixels (N, 2) fall on the detector (NaN counts as outside)."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        w, h = self.size_px
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= w - 0.5 - margin_px)
                    & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= h - 0.5 - margin_px))


@dataclass(frozen=True)
class CarmView:
    """C-arm settings of one view, as a C-arm reports them and as ``phantom.json`` stores them.

    ``primary_deg`` LAO(+)/RAO(-), ``secondary_deg`` CRAN(+)/CAUD(-), ``sid_mm`` source-to-image
    distance, ``sod_mm`` source-to-isocentre distance, ``pixel_mm`` detector pixel pitch,
    ``size_px`` image width and height (an int for square), ``isocenter_mm`` rotation centre (LPS).
    Defaults follow a clinical angiography system (SID 1100 mm, SOD 800 mm, 512 x 512).
    """

    primary_deg: float = 0.0
    secondary_deg: float = 0.0
    sid_mm: float = 1100.0
    sod_mm: float = 800.0
    pixel_mm: float = 0.4
    size_px: int | tuple[int, int] = 512
    isocenter_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("primary_deg", "secondary_deg", "sid_mm", "sod_mm", "pixel_mm"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not np.isfinite(value):
                raise InputError(f"must be a finite number, got {value!r}", field=name)
        if not 0 < self.sod_mm < self.sid_mm:
            raise InputError(f"need 0 < sod_mm < sid_mm, got sod_mm={self.sod_mm}, "
                             f"sid_mm={self.sid_mm}", field="sod_mm")
        if self.pixel_mm <= 0:
            raise InputError(f"must be positive, got {self.pixel_mm}", field="pixel_mm")
        if not (-180 <= self.primary_deg <= 180 and -90 < self.secondary_deg < 90):
            raise InputError("primary_deg must lie in [-180, 180] and secondary_deg in (-90, 90)",
                             field="primary_deg" if abs(self.primary_deg) > 180
                             else "secondary_deg")
        size = self.size_px if isinstance(self.size_px, int) else (
            tuple(self.size_px) if isinstance(self.size_px, (tuple, list)) else None)
        sizes = (size, size) if isinstance(size, int) else size
        if (sizes is None or len(sizes) != 2
                or not all(isinstance(s, int) and s > 0 for s in sizes)):
            raise InputError(f"must be a positive int or [width, height], got {self.size_px!r}",
                             field="size_px")
        object.__setattr__(self, "size_px", size)  # a list (from JSON) becomes a tuple
        iso = np.asarray(self.isocenter_mm, dtype=float)
        if iso.shape != (3,) or not np.isfinite(iso).all():
            raise InputError("must be three finite numbers", field="isocenter_mm")
        object.__setattr__(self, "isocenter_mm", tuple(float(x) for x in iso))

    @property
    def width_height_px(self) -> tuple[int, int]:
        if isinstance(self.size_px, int):
            return (self.size_px, self.size_px)
        return tuple(self.size_px)

    @property
    def pixel_mm_at_isocenter(self) -> float:
        """Pixel size in the isocentre plane: detector pitch divided by the magnification."""
        return self.pixel_mm * self.sod_mm / self.sid_mm

    def camera(self, ct_to_world: ArrayLike | None = None) -> Camera:
        """The pinhole camera of this view."""
        w, h = self.width_height_px
        f = self.sid_mm / self.pixel_mm
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        R_wc = carm_rotation(self.primary_deg, self.secondary_deg)
        source = np.asarray(self.isocenter_mm) - self.sod_mm * R_wc[:, 2]
        world_to_cam = se3.inverse(se3.from_rt(R_wc, source))
        return Camera(K=K, world_to_cam=world_to_cam, size_px=(w, h),
                      ct_to_world=np.eye(4) if ct_to_world is None else np.asarray(ct_to_world))

    def to_json(self) -> dict:
        """The ``phantom.json`` form of this view."""
        return {"primary_deg": self.primary_deg, "secondary_deg": self.secondary_deg,
                "sid_mm": self.sid_mm, "sod_mm": self.sod_mm, "pixel_mm": self.pixel_mm,
                "size_px": self.size_px if isinstance(self.size_px, int) else list(self.size_px),
                "isocenter_mm": list(self.isocenter_mm)}
