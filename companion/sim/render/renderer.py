"""`Renderer`: the camera's view of a world at a pose, made of the ground, object and sensor passes."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import r_world_cam
from companion.sim.render.ground import GroundPass
from companion.sim.render.lens import precompute, unpack
from companion.sim.render.objects import ObjectPass
from companion.sim.render.sensor import SensorEffects, SensorPass
from companion.sim.render.state import BANK_PAD, CHUNK_ROWS, COLS, F64, U8
from companion.sim.world import World
from companion.vision.camera import CameraModel

if TYPE_CHECKING:
    from companion.sim.scene import FieldFrame, FieldScene



class Renderer(GroundPass, ObjectPass, SensorPass):
    """Renders a camera model's view of a world; per-camera work is done once, in the constructor."""

    def __init__(self, camera: CameraModel, world: World, effects: SensorEffects | None = None,
                 seed: int = 0, lod_bias: float = 0.0, scene: FieldScene | None = None) -> None:
        self.camera = camera
        self.world = world
        self.scene = scene  #: field effects (companion.sim.scene), advanced once a frame; None: the ideal world
        self.last_frame: FieldFrame | None = None  #: what the scene gave the last frame (exposure, gain, ...)
        self.effects = effects if effects is not None else SensorEffects()
        self.seed = int(seed)
        self.lod_bias = float(lod_bias)
        if not -8.0 <= self.lod_bias <= 8.0:  # also keeps every footprint's float exponent in range
            raise ValueError(f"lod_bias must be within ±8 levels, got {lod_bias}")
        self._frame = 0
        pre = precompute(camera)
        self._pre = pre
        self.mask: NDArray[np.bool_] = pre["mask"]
        self._rows = pre["rows"]
        n_chunks = -(-self._rows // CHUNK_ROWS)
        self._chunk_rows = -(-self._rows // n_chunks)  # chunks of equal size (no sliver of a last chunk)
        self._vig: U8 | None = None
        self._vig_strength = -1.0
        # seeded noise bank (standard normal, 1/16 grey level units), read at a random offset per frame;
        # kept as its positive and negative parts so that adding it is two saturating 8-bit operations
        rng = np.random.default_rng([self.seed, 0x5EED])
        bank = np.clip(np.rint(rng.standard_normal(self._rows * COLS + BANK_PAD) * 16.0), -255, 255)
        self._bank = (np.maximum(bank, 0).astype(np.uint8), np.maximum(-bank, 0).astype(np.uint8))

    def render(self, position_ned: ArrayLike, roll: float, pitch: float, yaw: float,
               body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0), exposure: float = 1.0,
               t: float = 0.0) -> U8:
        """Image at a camera pose; `body_rates` (rad/s, FRD) blur it, `exposure` scales brightness,
        `t` (s) drives the slow illumination drift."""
        pos = np.asarray(position_ned, np.float64).reshape(3)
        if not np.all(np.isfinite(pos)) or not all(math.isfinite(v) for v in (roll, pitch, yaw, exposure, t)):
            raise ValueError("pose, exposure and t must be finite")
        w = self.world
        h = -pos[2]
        if w.gradient != (0.0, 0.0):
            h -= w.plane_height(float(pos[0]), float(pos[1]))  # height above the ground plane, vertically
        if h <= 0.01:
            raise ValueError(f"camera must be above the ground (down = {pos[2]:.3f} m, {h:.3f} m above the plane)")
        rng = np.random.default_rng([self.seed, 1, self._frame])
        self._frame += 1
        R = r_world_cam(roll, pitch, yaw)
        fr = self.scene.prepare(w, t, pos, yaw) if self.scene is not None else None
        self.last_frame = fr
        packed = self._ground(R, pos, h, fr)
        self._draw_objects(packed, R, pos, fr)
        e = self.effects
        blur_s = e.motion_blur_exposure_s
        if fr is not None and fr.exposure_s is not None and blur_s > 0:
            blur_s = fr.exposure_s  # the auto-exposure's exposure time is what smears the image
        if blur_s > 0 and any(r != 0 for r in body_rates):
            got = self._blur_field(body_rates, blur_s)
            if got is not None:
                cv2.bitwise_and(packed, self._pre["valid"], dst=packed)  # blur black, not ground, in at the rim
                packed = self._motion_blur(self._unpack(packed), *got)
        self._effects(packed, exposure, t, rng, 1.0 if fr is None else fr.gain)
        if self.scene is not None:
            self.scene.observe(self._mean_grey(packed), t)
        return self._unpack(packed)

    def _mean_grey(self, packed: U8) -> float:
        """Mean grey of the lens pixels (every 4th packed row): what an auto-exposure meters."""
        valid = self._pre["valid"]
        return float(cv2.mean(packed[::4], valid[::4])[0])

    def ground_point_pixel(self, point_ned: ArrayLike, position_ned: ArrayLike, roll: float, pitch: float,
                           yaw: float) -> tuple[F64, bool]:
        """Where the camera model predicts a world point in the image (for checks and overlays)."""
        R = r_world_cam(roll, pitch, yaw)
        p_cam = (np.asarray(point_ned, np.float64) - np.asarray(position_ned, np.float64)) @ R
        uv, ok = self.camera.project(p_cam.reshape(1, 3))
        return uv[0], bool(ok[0])

    def with_effects(self, effects: SensorEffects) -> Renderer:
        """A renderer sharing this one's precomputation with other sensor effects."""
        r = Renderer.__new__(Renderer)
        r.__dict__.update(self.__dict__)
        r.__dict__.pop("_buf", None)  # own work buffers, so both can render from different threads
        r.effects = replace(effects)
        return r

    def _unpack(self, packed: U8) -> U8:
        """The camera image from the packed tiles (pixels of no tile are black)."""
        return unpack(self._pre, self.camera, packed)
