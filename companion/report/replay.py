"""Rerun the vision pipeline on a recorded flight (keyframe store + live frames) and compare with what was
computed in flight: the library behind `companion replay` (thesis Fig. 4.2, failed-localisation rate)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from companion.config import VisionConfig
from companion.teach.session import load_summary
from companion.teach.store import KeyframeStore, StoreError
from companion.types import Attitude, Fix, Frame
from companion.vision.attempt import locate_in_order
from companion.vision.camera import CalibrationError, load_camera
from companion.vision.localizer import Localizer


def replay(d: Path, quiet: bool = True) -> dict[str, Any]:
    """Rerun every recorded vision attempt of one flight. Raises ValueError naming what is wrong."""
    try:
        meta = json.loads((d / "meta.json").read_text())
        camera = load_camera(meta["camera"])
        vision = VisionConfig.model_validate(meta["vision"])
    except (OSError, KeyError, ValueError, CalibrationError) as e:
        raise ValueError(f"{d}: unusable meta.json ({e})") from None
    try:
        store = KeyframeStore.open(d / meta.get("store", "teach.sqlite"), meta.get("calibration_hash"))
        _, feats = load_summary(store)
    except (StoreError, ValueError) as e:
        raise ValueError(f"{d}: {e}") from None
    loc = Localizer(camera, vision)
    n = same = failed = 0
    rows = []
    with (d / "frames.jsonl").open(encoding="utf-8") as fh:
        for line in fh:
            rec = json.loads(line)
            if "attempt" not in rec or not rec.get("image"):
                continue
            a = rec["attempt"]
            img = cv2.imread(str(d / rec["image"]), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{d / rec['image']}: unreadable frame")
            pred = [None if p is None else (float(p[0]), float(p[1])) for p in a["pred"]]
            att = Attitude(a["t"], *a["att"])
            res = locate_in_order(loc, Frame(a["t"], np.asarray(img, dtype=np.uint8), int(rec.get("seq") or 0)), att, a["h"], a["kfs"], pred, feats)
            n += 1
            if isinstance(res, Fix):
                live = rec.get("fix")
                ok = live is not None and (live["dx"], live["dy"], live["dyaw"], live["inliers"]) == \
                    (res.dx, res.dy, res.dyaw, res.inliers)
                rows.append(f"{rec.get('seq'):>6} kf {res.keyframe:>3} dx {res.dx:+.3f} dy {res.dy:+.3f} "
                            f"cons {res.consensus:.2f} {'same' if ok else 'DIFFERENT'}")
            else:
                failed += 1
                live = rec.get("nofix")
                ok = live is not None and live["reason"] == res.reason.name
                rows.append(f"{rec.get('seq'):>6} kf {res.keyframe:>3} NoFix {res.reason.value} {'same' if ok else 'DIFFERENT'}")
            same += ok
    store.close()
    if not quiet:
        print("\n".join(rows))
    return {"dir": str(d), "camera": meta["camera"], "frames": n, "reproduced": same,
            "failed_pct": round(100.0 * failed / n, 2) if n else None}
