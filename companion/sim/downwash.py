"""The vehicle near the ground: its outline seen from above (what casts its shadow) and its rotor
downwash on vegetation, which displaces the fine layer of grass, leaves and loose material (the
renderer's detail layer) with an amplitude and a frame-to-frame re-arrangement that follow the
downwash velocity at the ground; hard surfaces stay still."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.sim.light import LightMap

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

GRAVITY = 9.80665
AIR_DENSITY = 1.225  #: kg/m³, ISA sea level


@dataclass
class VehicleShape:
    """The vehicle seen from above (its shadow) and what sets its downwash: an X quad of `span_m`
    motor-to-motor diagonal, `prop_diameter_m` propellers, a central body; spinning propellers hide
    `prop_opacity` of the sun (blade area over disc area, smeared over the exposure)."""

    mass_kg: float = 1.5
    rotors: int = 4
    span_m: float = 0.45
    prop_diameter_m: float = 0.254
    body_m: tuple[float, float] = (0.20, 0.12)
    arm_width_m: float = 0.025
    prop_opacity: float = 0.12

    def outlines(self, north: float, east: float, yaw: float) -> list[tuple[list[F64], float]]:
        """The vehicle as seen straight from above, centred at (north, east) with heading `yaw` (rad):
        (outlines (north, east) in world metres, opacity) for the solid parts (body, arms, motors) and
        for the rotor discs."""
        if not hasattr(self, "_parts"):
            bl, bw = self.body_m
            solid = [np.array([[bl / 2, bw / 2], [bl / 2, -bw / 2], [-bl / 2, -bw / 2], [-bl / 2, bw / 2]])]
            discs = []
            r = self.span_m / 2
            ang = np.linspace(0.0, 2 * math.pi, 20, endpoint=False)
            disc = np.stack([np.cos(ang), np.sin(ang)], 1)
            for k in range(self.rotors):
                a = math.pi / self.rotors + 2 * math.pi * k / self.rotors
                u = np.array([math.cos(a), math.sin(a)])
                v = np.array([-u[1], u[0]]) * self.arm_width_m / 2
                solid.append(np.array([v, r * u + v, r * u - v, -v]))
                solid.append(r * u + 0.03 * disc)  # motor
                discs.append(r * u + self.prop_diameter_m / 2 * disc)
            self._parts = (solid, discs)
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, s], [-s, c]])  # row vectors (forward, right) @ rot -> (north, east)
        at = np.array([north, east])
        solid, discs = self._parts
        return [([p @ rot + at for p in solid], 1.0), ([p @ rot + at for p in discs], self.prop_opacity)]


@dataclass
class Downwash:
    """Rotor downwash on vegetation. Hover induced velocity v_h = √(T / 2ρA) (momentum theory; T the
    weight, A the rotors' disc area); below the vehicle the merged jet keeps about v_h down to
    `core_spans` motor spans and then decays like a round turbulent jet, as 1/h. At the ground it
    spreads over `spot_m` + `spread`·h. A blade of `blade_m` bends by blade·min(1, (u/u_bend)²),
    radially outward, of which `turbulence` flutters: that part is re-drawn each frame, keeping a
    correlation exp(−f·Δt) with the last one at the flutter rate f = 0.2·u / `blade_width_m`."""

    vehicle: VehicleShape = field(default_factory=VehicleShape)
    core_spans: float = 2.5
    spot_m: float = 0.25
    spread: float = 0.15
    blade_m: float = 0.04
    blade_width_m: float = 0.004
    bend_speed_m_s: float = 6.0
    turbulence: float = 0.4
    correlation_m: float = 0.015
    seed: int = 0
    _bank: F32 = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    _BANK = 256

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 0xD0E])
        bank = rng.standard_normal((self._BANK, self._BANK, 2)).astype(np.float32)
        k = np.fft.fftfreq(self._BANK)[:, None] ** 2 + np.fft.fftfreq(self._BANK)[None, :] ** 2
        filt = np.exp(-2.0 * (math.pi * 1.0) ** 2 * k)  # 1-cell Gaussian: the cell is half the correlation
        for c in range(2):
            ch = np.real(np.fft.ifft2(np.fft.fft2(bank[..., c]) * filt))
            bank[..., c] = ch / max(float(ch.std()), 1e-6)
        self._bank = np.ascontiguousarray(bank)
        self._rng = np.random.default_rng([self.seed, 0xD0F])

    def induced_velocity(self) -> float:
        """v_h = √(T / 2ρA), m/s (about 5.4 for 1.5 kg on four 10-inch propellers)."""
        v = self.vehicle
        area = v.rotors * math.pi * (v.prop_diameter_m / 2) ** 2
        return math.sqrt(v.mass_kg * GRAVITY / (2 * AIR_DENSITY * area))

    def ground_speed(self, height: float) -> float:
        """Downwash speed reaching the ground from `height` m (m/s)."""
        core = self.core_spans * self.vehicle.span_m
        return self.induced_velocity() * min(1.0, core / max(height, 1e-3))

    def amplitude(self, height: float) -> float:
        """Blade-tip displacement (m) on full vegetation under the vehicle at `height`."""
        u = self.ground_speed(height)
        return self.blade_m * min(1.0, (u / self.bend_speed_m_s) ** 2)

    def frame_correlation(self, height: float, dt: float) -> float:
        """Correlation of the fluttering part between frames dt apart."""
        f = 0.2 * self.ground_speed(height) / self.blade_width_m
        return math.exp(-f * dt)

    def fields(self, lm: LightMap, vehicle_ne: tuple[float, float], height: float, vegetation: float,
               dt: float, out_e: F32, out_n: F32) -> tuple[int, int, int, int] | None:
        """Displacement (east, north, m) of the ground's fine layer on the light map's texels, written
        into out_e / out_n inside the returned region (x0, y0, x1, y1); None when it is negligible
        (below a tenth of a millimetre or of a tenth of the ~h/350 footprint of a pixel below the camera:
        high above, or hard ground). Outside the region it is 0."""
        a = self.amplitude(height) * vegetation
        if a < 1e-4 or a < 0.1 * height / 350.0:  # under a tenth of mm, or of the pixel footprint below
            return None
        n = lm.n
        R = self.spot_m + self.spread * height
        X, Y = lm.texel(np.array([vehicle_ne[0]]), np.array([vehicle_ne[1]]))
        rad = 3.0 * R * lm.scale
        x0, x1 = max(int(X[0] - rad), 0), min(int(X[0] + rad) + 2, n)
        y0, y1 = max(int(Y[0] - rad), 0), min(int(Y[0] + rad) + 2, n)
        if x1 <= x0 or y1 <= y0:
            return None
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        de = (xx - np.float32(X[0])) / np.float32(lm.scale)  # metres east of the point below the vehicle
        dn = -(yy - np.float32(Y[0])) / np.float32(lm.scale)
        r = np.sqrt(de * de + dn * dn) + np.float32(1e-4)
        env = (1.0 / (1.0 + (r / np.float32(R)) ** 2) ** 1.5).astype(np.float32)
        steady = np.float32(a * (1.0 - self.turbulence)) * env / r
        # fluttering part: the bank (attached to the ground) at a fixed and at a new random offset
        rho = self.frame_correlation(height, dt)
        cell = self.correlation_m / 2.0
        e0 = lm.centre[1] + (x0 - n / 2) / lm.scale
        n0 = lm.centre[0] - (y0 - n / 2) / lm.scale
        fl = np.zeros((y1 - y0, x1 - x0, 2), np.float32)
        for w, off in ((math.sqrt(rho), (0.0, 0.0)), (math.sqrt(max(0.0, 1.0 - rho)),
                                                     tuple(self._rng.uniform(0, self._BANK * cell, 2)))):
            if w < 1e-3:
                continue
            M = np.array([[1.0 / (lm.scale * cell), 0.0, (e0 + off[0]) / cell],
                          [0.0, 1.0 / (lm.scale * cell), (-n0 + off[1]) / cell]])
            wb = cv2.warpAffine(self._bank, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_WRAP)
            fl += np.float32(w) * wb
        amp = np.float32(a * self.turbulence) * env
        out_e[y0:y1, x0:x1] = steady * de + amp * fl[..., 0]
        out_n[y0:y1, x0:x1] = steady * dn + amp * fl[..., 1]
        return x0, y0, x1, y1
