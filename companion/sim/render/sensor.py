"""The camera's sensor in the renderer: `SensorEffects` (noise, gain, vignetting, exposure wobble,
illumination drift, motion blur) and the pass that applies them to the packed pixels, seeded."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from companion.geometry import R_BODY_CAM
from companion.sim.render.state import BANK_PAD, COLS, F32, U8, RenderState


@dataclass(frozen=True)
class SensorEffects:
    """Camera effects; defaults are on and roughly those of an 8-bit global-shutter machine camera."""

    noise_sigma: float = 1.5  #: read noise, grey levels (at gain 1)
    shot_noise: float = 0.04  #: shot-noise variance per grey level of signal (at gain 1)
    gain: float = 1.0  #: analog gain: scales the signal and the noise
    vignetting: float = 0.35  #: brightness lost at the edge of the field of view (0 = none)
    motion_blur_exposure_s: float = 0.004  #: exposure time that turns body rates into blur
    exposure_jitter: float = 0.01  #: frame-to-frame relative exposure noise (auto-exposure wobble)
    illumination_drift: float = 0.03  #: amplitude of slow illumination change over time t (clouds)
    illumination_period_s: float = 40.0  #: period of that change

    @classmethod
    def none(cls) -> SensorEffects:
        """No effects at all: exact geometry and exact texture values (for tests)."""
        return cls(noise_sigma=0.0, shot_noise=0.0, gain=1.0, vignetting=0.0, motion_blur_exposure_s=0.0,
                   exposure_jitter=0.0, illumination_drift=0.0)

    def __post_init__(self) -> None:
        for name in ("noise_sigma", "shot_noise", "gain", "vignetting", "motion_blur_exposure_s",
                     "exposure_jitter", "illumination_drift", "illumination_period_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"SensorEffects.{name} must be finite and >= 0, got {v}")
        if self.vignetting >= 1.0:
            raise ValueError("SensorEffects.vignetting must be < 1")
        if self.illumination_period_s <= 0:
            raise ValueError("SensorEffects.illumination_period_s must be > 0")


class SensorPass(RenderState):
    """Vignetting, gain, noise and motion blur of the packed pixels (mixed into `Renderer`)."""

    def _vignette(self, strength: float) -> U8:
        """Packed vignetting gains ×255 (the edge of the field of view loses `strength`)."""
        if self._vig is None or self._vig_strength != strength:
            x = self._pre["theta"] / max(self._pre["theta_max"], 1e-6)
            g = 1.0 - strength * x**2.5
            self._vig = np.clip(np.rint(g * 255.0), 0, 255).astype(np.uint8).reshape(self._rows, COLS)
            self._vig_strength = strength
        return self._vig

    def _effects(self, packed: U8, exposure: float, t: float, rng: np.random.Generator, analog: float = 1.0) -> None:
        """Gain, vignetting and noise, in place on the packed lens pixels; then black outside the lens.
        `analog` is an extra analog gain (the auto-exposure's): it scales signal and noise alike."""
        e = self.effects
        gain = exposure * e.gain * analog
        if e.exposure_jitter > 0:
            gain *= max(0.0, 1.0 + e.exposure_jitter * float(rng.standard_normal()))
        if e.illumination_drift > 0:
            phase = (self.seed % 1000) * 0.618
            gain *= 1.0 + e.illumination_drift * math.sin(2 * math.pi * t / e.illumination_period_s + phase)
        noisy = e.noise_sigma > 0 or e.shot_noise > 0
        if noisy:
            # per-pixel sigma (in 1/8 grey levels) from the signal, times the noise bank at a random offset
            sig_lut = self._sigma_lut(e if analog == 1.0 else replace(e, gain=e.gain * analog))
            o = int(rng.integers(0, BANK_PAD + 1))
            pos, neg = (bk[o:o + self._rows * COLS].reshape(self._rows, COLS) for bk in self._bank)
            if rng.random() < 0.5:
                pos, neg = neg, pos
        vig = self._vignette(e.vignetting) if e.vignetting > 0 else None
        valid = self._pre["valid"]
        b = self._buffers()
        step = self._chunk_rows
        for r0 in range(0, self._rows, step):  # in chunks: the temporaries stay in the cache
            r1 = min(r0 + step, self._rows)
            pc = packed[r0:r1]
            if vig is not None:
                cv2.multiply(pc, vig[r0:r1], dst=pc, scale=gain / 255.0)
            elif gain != 1.0:
                cv2.convertScaleAbs(pc, dst=pc, alpha=gain)
            if noisy:
                sig, part = b["sig"][:r1 - r0], b["part"][:r1 - r0]
                cv2.LUT(pc, sig_lut, dst=sig)
                cv2.multiply(pos[r0:r1], sig, dst=part, scale=1.0 / 128.0)
                cv2.multiply(neg[r0:r1], sig, dst=sig, scale=1.0 / 128.0)
                cv2.add(pc, part, dst=pc)  # a pixel gets either a positive or a negative part
                cv2.subtract(pc, sig, dst=pc)
            cv2.bitwise_and(pc, valid[r0:r1], dst=pc)

    def _sigma_lut(self, e: SensorEffects) -> U8:
        """Noise sigma per grey level, in 1/8 grey levels (for `cv2.LUT`)."""
        key = (e.gain, e.noise_sigma, e.shot_noise)
        if getattr(self, "_sig_key", None) != key:
            levels = np.arange(256, dtype=np.float64)
            sig = np.sqrt((e.gain * e.noise_sigma) ** 2 + e.gain * e.shot_noise * levels) * 8.0
            self._sig = np.clip(np.rint(sig), 0, 255).astype(np.uint8).reshape(1, 256)
            self._sig_key = key
        return self._sig

    def _unit_flows(self) -> tuple[F32, F32, F32, F32]:
        """Image motion (px per rad) of every packed pixel for a unit rotation about each camera axis,
        and the packed pixels' own image coordinates (all (rows, cols, 2))."""
        if "flows" not in self._pre:
            cam = self.camera
            H, W = cam.height, cam.width
            step = 4  # the flow fields are smooth: compute on a coarse grid, interpolate
            vv, uu = np.mgrid[0:H + step:step, 0:W + step:step]
            gh, gw = vv.shape
            px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
            rays, ok = cam.unproject(px)
            v_p, u_p = np.divmod(self._pre["flat"], W)
            at = np.stack([u_p, v_p], axis=1).astype(np.float32).reshape(self._rows, COLS, 2)
            eps = 1e-3
            flows, nodes = [], []
            for axis in range(3):
                wv = np.zeros(3)
                wv[axis] = eps
                # camera rotating by w: scene rays in the camera frame rotate by -w
                uv, ok2 = cam.project(rays - np.cross(wv, rays))
                f = np.where((ok & ok2)[:, None], (uv - px) / eps, 0.0).astype(np.float32).reshape(gh, gw, 2)
                flows.append(np.asarray(cv2.remap(f, at / np.float32(step), None, cv2.INTER_LINEAR), np.float32))
                nodes.append(f.reshape(-1, 2).astype(np.float64))
            self._pre["flows"] = (flows[0], flows[1], flows[2], at)
            self._pre["flow_nodes"] = np.stack(nodes)  # (axis, node, 2): the coarse grid the flows interpolate
        flows_t: tuple[F32, F32, F32, F32] = self._pre["flows"]
        return flows_t

    def _blur_flow(self, rates_frd: tuple[float, float, float], exposure_s: float) -> F32 | None:
        """Per packed pixel, the image motion (px) during the exposure; None if it stays under 0.5 px."""
        got = self._blur_field(rates_frd, exposure_s)
        return None if got is None else got[0]

    def _blur_field(self, rates_frd: tuple[float, float, float], exposure_s: float) -> tuple[F32, float] | None:
        """`_blur_flow` and its largest |component| (px), made chunk by chunk (each chunk's sum and
        extremes while it is in the cache)."""
        w_cam = R_BODY_CAM.T @ np.asarray(rates_frd, np.float64) * exposure_s
        fx, fy, fz, _ = self._unit_flows()
        if "flow_max" not in self._pre:  # per axis, the largest image motion component of a unit rotation
            self._pre["flow_max"] = np.array([float(np.abs(f).max()) for f in (fx, fy, fz)])
        if float(np.abs(w_cam) @ self._pre["flow_max"]) < 0.5:
            return None  # a bound on every pixel's motion: no need to build the flow field
        # a tighter bound: every packed pixel's flow is a convex (bilinear) mix of coarse-grid nodes, so
        # it is no larger than the largest node's (less a margin far above float32 rounding)
        nodes = np.tensordot(w_cam, self._pre["flow_nodes"], axes=1)
        if float(np.abs(nodes).max()) < 0.5 - 1e-3:
            return None
        b = self._buffers()
        if "flow" not in b:
            b["flow"] = np.empty_like(fx)
        flow = b["flow"]
        w0, w1, w2 = (float(v) for v in w_cam)
        length = 0.0
        step = self._chunk_rows
        for r0 in range(0, self._rows, step):
            f = flow[r0:r0 + step]
            cv2.addWeighted(fx[r0:r0 + step], w0, fy[r0:r0 + step], w1, 0.0, dst=f)
            cv2.scaleAdd(fz[r0:r0 + step], w2, f, dst=f)
            lo, hi, _, _ = cv2.minMaxLoc(f.reshape(f.shape[0], -1))
            length = max(length, -lo, hi)
        return (flow, length) if length >= 0.5 else None

    def _motion_blur(self, img: U8, flow: F32, length: float | None = None) -> U8:
        """Packed pixels of `img` averaged along their motion (`taps` samples over the exposure), chunk
        by chunk (each chunk's tap coordinates, samples and sum stay in the cache). `length`: the
        largest |component| of `flow` (px), if known."""
        if length is None:
            lo, hi, _, _ = cv2.minMaxLoc(flow.reshape(flow.shape[0], -1))
            length = max(-lo, hi)  # the largest |component|, without an array of absolute values
        taps = int(min(9, max(2, math.ceil(length))))
        base = self._unit_flows()[3]
        step = self._chunk_rows
        b = self._buffers()
        if "blur" not in b:
            b["blur"] = (np.empty((step, COLS, 2), np.float32), np.empty((step, COLS), np.uint8),
                         np.empty((step, COLS), np.float32), np.empty((self._rows, COLS), np.uint8))
        mp, tap, acc, out = b["blur"]
        shifts = [float(s) for s in np.linspace(-0.5, 0.5, taps)]
        scale_add, remap, linear, constant = cv2.scaleAdd, cv2.remap, cv2.INTER_LINEAR, cv2.BORDER_CONSTANT
        for r0 in range(0, flow.shape[0], step):
            fc, bc, oc = flow[r0:r0 + step], base[r0:r0 + step], out[r0:r0 + step]
            m = fc.shape[0]
            mc, tc, ac = mp[:m], tap[:m], acc[:m]
            if taps == 2:  # the usual case (under 2 px): the mean of two 8-bit samples, rounded as below
                scale_add(fc, shifts[0], bc, dst=mc)
                remap(img, mc, None, linear, tc, constant)
                scale_add(fc, shifts[1], bc, dst=mc)
                remap(img, mc, None, linear, oc, constant)
                cv2.addWeighted(tc, 0.5, oc, 0.5, 0.0, dst=oc)
                continue
            ac.fill(0.0)
            for s in shifts:
                scale_add(fc, s, bc, dst=mc)
                remap(img, mc, None, linear, tc, constant)
                cv2.accumulate(tc, ac)
            cv2.convertScaleAbs(ac, dst=oc, alpha=1.0 / taps)
        return out
