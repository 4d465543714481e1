"""The teach pass as one object: keyframe policy, feature extraction, the store, and at the end the
chained registrations down to the ground anchor and the home learnability score.

Pure apart from the store (the one core module allowed to touch disk). The app calls it frame by frame
while ASCEND_RECORD lasts and `finish()` once when the climb is over; its heavy calls are run off the
event loop by the app.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.geometry import rot_2d
from companion.teach.model import KeyframeInfo, TeachSummary
from companion.teach.policy import KeyframePolicy
from companion.teach.store import KeyframeStore, StoredKeyframe
from companion.types import Attitude, Fix, Frame, NoFix
from companion.vision.localizer import GroundFeatures, Localizer


def to_features(kf: StoredKeyframe) -> GroundFeatures:
    i = kf.info
    return GroundFeatures(px=kf.px, rays=kf.rays, ground=kf.ground, descriptors=kf.descriptors,
                          height_m=i.height_m, roll=i.roll, pitch=i.pitch)


@dataclass(frozen=True, slots=True)
class ChainLink:
    index: int
    parent: int
    ok: bool
    consensus: float


def chain_to_anchor(kfs: list[StoredKeyframe], locate: Callable[[StoredKeyframe, StoredKeyframe], Fix | NoFix],
                    scale: float = 1.5) -> tuple[list[tuple[float, float, bool]], list[ChainLink]]:
    """Offset of every keyframe's nadir from the anchor's (NED, m), by chaining visual registrations.

    Each keyframe is registered against the lowest earlier keyframe at least 1/scale of its height (a few
    long links instead of many short ones, so errors add up less); where a registration fails the
    autopilot's recorded positions bridge the link. kfs must be sorted by height, anchor first.
    """
    out: list[tuple[float, float, bool]] = [(0.0, 0.0, True)]
    links: list[ChainLink] = []
    for k in range(1, len(kfs)):
        h = kfs[k].info.height_m
        parent = next((j for j in range(k) if kfs[j].info.height_m >= h / scale), k - 1)
        pk, ck = kfs[parent].info, kfs[k].info
        res = locate(kfs[k], kfs[parent])
        an, ae, _ = out[parent]
        if isinstance(res, Fix):
            d = rot_2d(pk.yaw) @ np.array([res.dx, res.dy])
            out.append((an + float(d[0]), ae + float(d[1]), out[parent][2]))
            links.append(ChainLink(ck.index, pk.index, True, res.consensus))
        else:
            out.append((an + ck.north - pk.north, ae + ck.east - pk.east, False))
            links.append(ChainLink(ck.index, pk.index, False, 0.0))
    return out, links


def blur_score(image: NDArray[np.uint8]) -> float:
    """Variance of the Laplacian, normalised to [0, 1] (1: sharp)."""
    v = float(cv2.Laplacian(image, cv2.CV_32F).var())
    return min(1.0, v / 200.0)


class TeachSession:
    """Records one takeoff into a KeyframeStore."""

    def __init__(self, cfg: Config, localizer: Localizer, store: KeyframeStore) -> None:
        self.cfg = cfg
        self.localizer = localizer
        self.store = store
        self.policy = KeyframePolicy(cfg.teach, half_fov_deg=cfg.vision.virtual_fov_deg / 2.0)
        self.count = 0
        self.ground_ne: tuple[float, float] | None = None
        self.quality: list[float] = []
        self.summary: TeachSummary | None = None
        self.links: list[ChainLink] = []

    def set_ground(self, north: float, east: float) -> None:
        """Autopilot position on the ground (at arming, then until liftoff): the takeoff point."""
        north, east = float(north), float(east)  # a numpy scalar's repr would not read back as a number
        self.ground_ne = (north, east)
        self.store.set_meta("ground", f"{north!r},{east!r}")

    def consider(self, frame: Frame, att: Attitude, height_m: float, north: float, east: float, down: float) -> bool:
        """Take this frame as a keyframe if the policy says so. Returns True when one was stored."""
        rate = math.sqrt(att.p**2 + att.q**2 + att.r**2)
        dec = self.policy.consider(height_m, att.roll, att.pitch, rate, north, east)
        if not dec.take:
            return False
        try:
            gf = self.localizer.describe(frame.image, att.roll, att.pitch, height_m)
        except ValueError:
            self.policy.count -= 1  # not usable: let the policy try the next frame
            return False
        info = KeyframeInfo(self.count, height_m, att.roll, att.pitch, att.yaw, north, east, down, frame.t)
        self.store.add(StoredKeyframe(info, frame.image, gf.px, gf.rays, gf.ground, gf.descriptors))
        self._quality(frame.image, gf)
        self.count += 1
        return True

    def _quality(self, image: NDArray[np.uint8], gf: GroundFeatures) -> None:
        n = len(gf)
        feat = min(1.0, n / (0.5 * self.cfg.vision.orb_features))
        if n:
            w, h = self.cfg.vision.virtual_width_px, self.cfg.vision.virtual_height_px
            cells = {(int(4 * x / w), int(4 * y / h)) for x, y in gf.px}
            spread = len(cells) / 16.0
        else:
            spread = 0.0
        self.quality.append(feat * spread * (0.5 + 0.5 * blur_score(image)))

    def provisional(self) -> tuple[TeachSummary, dict[int, GroundFeatures]]:
        """The recorded keyframes with anchor offsets from the autopilot's positions only (nothing
        chained, nothing written): what the app holds while `finish()` computes the chain. It lets the
        landing logic know a teach exists; a landing must not fly on it."""
        kfs = self.store.load()
        if not kfs:
            raise ValueError("no keyframes recorded")
        a = kfs[0].info
        infos = tuple(replace(k.info, anchor_n=k.info.north - a.north, anchor_e=k.info.east - a.east, chained=False)
                      for k in kfs)
        return TeachSummary(infos, *self._target(a), 1.0), {k.info.index: to_features(k) for k in kfs}

    def _target(self, anchor: KeyframeInfo) -> tuple[float, float]:
        """The takeoff point relative to the anchor's nadir (the anchor's own position if none was set)."""
        gn, ge = self.ground_ne if self.ground_ne is not None else (anchor.north, anchor.east)
        return gn - anchor.north, ge - anchor.east

    def finish(self) -> TeachSummary:
        """Chain the keyframes to the anchor, score learnability, mark the store complete."""
        kfs = self.store.load()
        if not kfs:
            raise ValueError("no keyframes recorded")
        return self._summarise(kfs, compute_chain=True)

    def _summarise(self, kfs: list[StoredKeyframe], compute_chain: bool) -> TeachSummary:
        if compute_chain:
            feats = {k.info.index: to_features(k) for k in kfs}

            def locate(child: StoredKeyframe, parent: StoredKeyframe) -> Fix | NoFix:
                ci = child.info
                return self.localizer.locate(Frame(ci.t, child.image, ci.index),
                                             Attitude(ci.t, ci.roll, ci.pitch, ci.yaw), ci.height_m,
                                             feats[parent.info.index], parent.info.index)

            offsets, self.links = chain_to_anchor(kfs, locate)
            self.store.update_anchors([(kf.info.index, an, ae, ok)
                                       for kf, (an, ae, ok) in zip(kfs, offsets, strict=True)])
            kfs = self.store.load()
        low = [q for q, k in zip(self.quality, kfs, strict=False) if k.info.height_m <= 2.0] or self.quality or [0.0]
        linkq = [lk.consensus if lk.ok else 0.0 for lk in self.links] or [1.0]
        score = 0.5 * float(np.mean(low)) + 0.5 * float(np.mean(linkq))
        self.store.set_meta("learnability", f"{score:.4f}")
        self.store.set_meta("complete", "1")
        self.summary = TeachSummary(tuple(k.info for k in kfs), *self._target(kfs[0].info), score)
        return self.summary


def load_summary(store: KeyframeStore) -> tuple[TeachSummary, dict[int, GroundFeatures]]:
    """A completed store as the landing needs it. Raises StoreError if it is corrupt, ValueError if empty."""
    kfs = store.load()
    if not kfs:
        raise ValueError(f"{store.path}: no keyframes")
    a = kfs[0].info
    g = store.meta("ground")
    try:
        gn, ge = (float(x) for x in g.split(",")) if g else (a.north, a.east)
    except ValueError:
        gn, ge = a.north, a.east
    score = float(store.meta("learnability") or 1.0)
    summary = TeachSummary(tuple(k.info for k in kfs), gn - a.north, ge - a.east, score)
    return summary, {k.info.index: to_features(k) for k in kfs}
