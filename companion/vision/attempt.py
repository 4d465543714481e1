"""One vision attempt as the landing runs it, shared by the app and `companion replay` so a replay
reproduces the live fixes exactly: try each requested keyframe in order, first Fix wins."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from companion.types import Attitude, Fix, Frame, NoFix, NoFixReason
from companion.vision.localizer import GroundFeatures, Localizer


def locate_in_order(localizer: Localizer, frame: Frame, attitude: Attitude, height_m: float,
                    keyframes: Sequence[int], predicted: Sequence[tuple[float, float] | None],
                    features: Mapping[int, GroundFeatures]) -> Fix | NoFix:
    """The first Fix over `keyframes` (keyframe indices), else the first keyframe's NoFix."""
    first: Fix | NoFix | None = None
    for idx, pred in zip(keyframes, predicted, strict=True):
        feats = features.get(idx)
        if feats is None:
            continue
        res = localizer.locate(frame, attitude, height_m, feats, idx, pred)
        if isinstance(res, Fix):
            return res
        first = first or res
    return first if first is not None else NoFix(frame.t, NoFixReason.NO_KEYFRAME)
