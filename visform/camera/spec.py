"""Camera, marker-geometry and image-effect parameters, validated from TOML."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visform.camera.lens import Lens, intrinsics, lens_from_values
from visform.common.errors import InputError
from visform.common.tables import Table, check_rgb
from visform.common.types import Matrix3

CODECS = ("h264", "hevc", "mp4v")                   # 4:2:0 round trips of visform.camera.codec
CHROMA_LOCATIONS = ("left", "center", "topleft")     # where it sites chroma (h264, hevc)


@dataclass(frozen=True)
class CameraSpec:
    """A fixed camera over the floor. Either `homography` (world metres to
    pixels) is given, or it follows from the pose: a pinhole of focal length
    `focal_px` and principal point `principal`, at `height` metres over the
    floor point `position`, turned by `yaw_deg` about the vertical (0: image u
    along world +x, image v along world -y) and tilted by `tilt_deg` from
    looking straight down. The homography maps to ideal (undistorted) pixels;
    `distortion` (OpenCV's k1, k2, p1, p2, k3, or k1..k4 with
    ``lens_model = "fisheye"``) makes the frames distorted, with intrinsics K
    from `focal_px` and `principal` (see visform.camera.lens). Without
    `distortion`: a pinhole camera, raw pixels = ideal pixels. `id` names the
    camera among several over one floor (a scenario's ``[[cameras]]``, a
    calibration file's ``[[cameras]]``, matched by id)."""

    width: int = 640
    height_px: int = 480
    fps: float = 30.0
    latency_frames: int = 0
    focal_px: float = 600.0
    principal: tuple[float, float] | None = None   # default: image centre
    height: float = 1.5
    tilt_deg: float = 0.0
    yaw_deg: float = 0.0
    position: tuple[float, float] = (0.0, 0.0)
    matrix: Matrix3 | None = None                    # given homography, if any
    distortion: tuple[float, ...] = ()               # empty: no lens distortion
    lens_model: str = "standard"                     # or "fisheye"
    id: int = 1
    effects: "EffectsSpec | None" = None             # its own effects (None: the scenario's [effects])

    @classmethod
    def from_table(cls, t: Table) -> "CameraSpec":
        width = t.int("width", 640, low=16, high=8192)
        height_px = t.int("height_px", 480, low=16, high=8192)
        principal = t.vector("principal", 2, None) if t.has("principal") else None
        spec = cls(
            width=width,
            height_px=height_px,
            fps=t.float("fps", 30.0, positive=True, high=1000.0),
            latency_frames=t.int("latency_frames", 0, low=0, high=100),
            focal_px=t.float("focal_px", 600.0, positive=True),
            principal=None if principal is None else (float(principal[0]), float(principal[1])),
            height=t.float("height", 1.5, positive=True),
            tilt_deg=t.float("tilt_deg", 0.0, low=-60.0, high=60.0),
            yaw_deg=t.float("yaw_deg", 0.0, low=-360.0, high=360.0),
            position=tuple(t.vector("position", 2, [0.0, 0.0])),
            matrix=t.matrix("homography", (3, 3), None),
            distortion=tuple(float(v) for v in t.vector("distortion", None, [])),
            lens_model=t.str("lens_model", "standard", choices=("standard", "fisheye")),
            id=t.int("id", 1, low=1, high=999),
        )
        t.done()
        if spec.matrix is not None and abs(np.linalg.det(spec.matrix)) < 1e-12:
            raise InputError(f"{t.where}.homography: singular matrix")
        if spec.distortion:
            lens_from_values(spec.intrinsics(), spec.distortion, spec.lens_model, spec.size,
                             t.where.rstrip(":"))
        return spec

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, OpenCV's order."""
        return self.width, self.height_px

    def intrinsics(self) -> Matrix3:
        """K (3, 3): `focal_px`, `principal` (default the image centre)."""
        cx, cy = self.principal if self.principal is not None else (
            (self.width - 1) / 2.0, (self.height_px - 1) / 2.0)
        return intrinsics(self.focal_px, (cx, cy))

    def lens(self) -> Lens | None:
        """The lens distortion model, or None for a pinhole camera."""
        if not self.distortion:
            return None
        return Lens(self.intrinsics(), self.distortion, self.lens_model)

    def homography(self) -> Matrix3:
        """World metres (x, y, 1) to ideal image pixels (u, v, 1)."""
        if self.matrix is not None:
            return np.array(self.matrix, dtype=float)
        K = self.intrinsics()
        yaw, tilt = np.radians(self.yaw_deg), np.radians(self.tilt_deg)
        # Camera axes (rows) in world coordinates, looking down: x_c = +x, y_c = -y, z_c = -z.
        down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        c, s = np.cos(yaw), np.sin(yaw)
        rz = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])     # world -> yawed world
        ct, st = np.cos(tilt), np.sin(tilt)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])  # pitch about camera x
        R = rx @ down @ rz
        centre = np.array([self.position[0], self.position[1], self.height])
        t = -R @ centre
        H = K @ np.column_stack([R[:, 0], R[:, 1], t])
        return H / H[2, 2]


@dataclass(frozen=True)
class Occluder:
    """A rectangle (pixels) that moves over the scene from `start` (its centre
    at t_on) at `velocity` (px/s), visible during [t_on, t_off). `size` is
    (along, across) its long axis, turned `angle` degrees from the image's +u
    towards +v: 0 keeps it axis-aligned (size = width, height); a long thin
    one at any angle is a pole."""

    size: tuple[float, float]
    start: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    t_on: float = 0.0
    t_off: float = float("inf")
    colour: tuple[int, int, int] = (90, 80, 70)
    angle: float = 0.0


@dataclass(frozen=True)
class EffectsSpec:
    """Image effects, all off by default. Each is seeded by the run's seed."""

    noise_sigma: float = 0.0           # Gaussian sensor noise, grey levels
    blur_sigma: float = 0.0            # Gaussian blur, pixels
    gradient: float = 0.0              # linear lighting ramp across the frame, fraction
    vignette: float = 0.0              # darkening at the corners, fraction
    brightness_amplitude: float = 0.0  # global brightness oscillation, fraction
    brightness_period: float = 10.0    # s
    jpeg_quality: int = 0              # 0: off, else 1-100
    distractors: int = 0               # marker-coloured non-robot objects on the floor
    floor: str = "plain"               # "plain", "texture" or an image path
    floor_colour: tuple[int, int, int] = (150, 150, 145)
    occluders: tuple[Occluder, ...] = ()
    field: str = "none"                # "vss": a robot-soccer field in the arena (lines, rails, a ball)
    opponents: int = 0                 # static robots of another team, multi-colour square tags
    tint: float = 0.0                  # colour-temperature ramp across the frame: red and blue gains 1 -/+ tint/2
    veil: float = 0.0                  # whitish veil (glare) growing to the corners, fraction of white there
    codec: str = "none"                # 4:2:0 round trip of whole frames (dataset make): h264, hevc, mp4v
    codec_crf: int = -1                # its constant rate factor 0-51 (-1: the encoder's default)
    chroma_location: str = "left"      # its chroma siting (h264, hevc): left, center, topleft

    @classmethod
    def from_table(cls, t: Table) -> "EffectsSpec":
        occluders = []
        if t.has("occluders"):
            for o in t.tables("occluders"):
                occluders.append(Occluder(
                    size=tuple(o.vector("size", 2, positive=True)),
                    start=tuple(o.vector("start", 2)),
                    velocity=tuple(o.vector("velocity", 2, [0.0, 0.0])),
                    t_on=o.float("t_on", 0.0, nonnegative=True),
                    t_off=o.float("t_off", 1e9, nonnegative=True),
                    colour=check_rgb(o.raw("colour", [90, 80, 70]), f"{o.where}.colour"),
                    angle=o.float("angle", 0.0, low=-360.0, high=360.0),
                ))
                o.done()
        spec = cls(
            noise_sigma=t.float("noise_sigma", 0.0, nonnegative=True, high=100.0),
            blur_sigma=t.float("blur_sigma", 0.0, nonnegative=True, high=20.0),
            gradient=t.float("gradient", 0.0, low=-0.9, high=0.9),
            vignette=t.float("vignette", 0.0, nonnegative=True, high=0.9),
            brightness_amplitude=t.float("brightness_amplitude", 0.0, nonnegative=True, high=0.9),
            brightness_period=t.float("brightness_period", 10.0, positive=True),
            jpeg_quality=t.int("jpeg_quality", 0, low=0, high=100),
            distractors=t.int("distractors", 0, low=0, high=1000),
            floor=t.str("floor", "plain"),
            floor_colour=check_rgb(t.raw("floor_colour", [150, 150, 145]), f"{t.where}.floor_colour"),
            occluders=tuple(occluders),
            field=t.str("field", "none", choices=("none", "vss")),
            opponents=t.int("opponents", 0, low=0, high=100),
            tint=t.float("tint", 0.0, low=-0.9, high=0.9),
            veil=t.float("veil", 0.0, nonnegative=True, high=0.9),
            codec=t.str("codec", "none", choices=("none",) + CODECS),
            codec_crf=t.int("codec_crf", -1, low=-1, high=51),
            chroma_location=t.str("chroma_location", "left", choices=CHROMA_LOCATIONS),
        )
        t.done()
        if spec.codec == "mp4v" and (spec.codec_crf != -1 or t.has("chroma_location")):
            raise InputError(f"{t._name('codec')}: mp4v goes through OpenCV's VideoWriter: "
                             "give no codec_crf or chroma_location")
        return spec

    def codec_options(self) -> dict:
        """Keyword arguments of `visform.camera.codec.round_trip` / `write_video`."""
        if self.codec == "mp4v":
            return {"codec": "mp4v"}
        return {"codec": self.codec, "crf": None if self.codec_crf < 0 else self.codec_crf,
                "chroma_location": self.chroma_location}
