"""Landing report: top-down takeoff and landing paths over the ground, error and consensus over time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

LANDING_STATES = {"RETURN", "DESCEND_MATCH", "RECOVERY_CLIMB", "HOLD_1M", "FINAL_DESCENT", "LANDED"}


def write_report(path: Path, records: list[dict[str, Any]], result: dict[str, Any], world: Any = None) -> None:
    """PNG report of one landing. `records` are the per-frame log records (with "truth" in simulation)."""
    take = np.array([r["truth"] for r in records if r.get("state") == "ASCEND_RECORD" and "truth" in r]).reshape(-1, 3)
    land = np.array([r["truth"] for r in records if r.get("state") in LANDING_STATES and "truth" in r]).reshape(-1, 3)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5.5), gridspec_kw={"width_ratios": [1, 1.3]})
    pts = np.vstack([take[:, :2], land[:, :2]]) if len(take) + len(land) else np.zeros((1, 2))
    c = pts.mean(axis=0)
    half = max(2.0, float(np.abs(pts - c).max()) * 1.15)
    n0, n1, e0, e1 = c[0] - half, c[0] + half, c[1] - half, c[1] + half
    sample = getattr(world, "sample_ground", None)
    if callable(sample):  # the simulated ground under the paths, top-down
        px = 300
        nn, ee = np.meshgrid(np.linspace(n0, n1, px), np.linspace(e0, e1, px), indexing="ij")
        img = np.asarray(sample(nn, ee, np.full(nn.shape, (n1 - n0) / px))).reshape(px, px)
        ax.imshow(img, cmap="gray", extent=(e0, e1, n0, n1), origin="lower", vmin=0, vmax=255)
    if len(take):
        ax.plot(take[:, 1], take[:, 0], "-", color="black", lw=2, label="takeoff (teach)")
    if len(land):
        ax.plot(land[:, 1], land[:, 0], "-", color="orange", lw=2, label="landing")
    tko, td = result.get("takeoff"), result.get("touchdown")
    if tko:
        ax.plot(tko[1], tko[0], "o", mfc="none", mec="lime", ms=12, mew=2, label="takeoff point")
    if td:
        ax.plot(td[1], td[0], "x", color="red", ms=12, mew=2, label="touchdown")
    ax.set_xlim(e0, e1)
    ax.set_ylim(n0, n1)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    err = result.get("landing_error_m")
    base = result.get("baseline_error_m")
    ax.set_title(f"landing error {err if err is not None else 'n/a'} m; plain RTL {base if base is not None else 'n/a'} m")
    ax.legend(loc="upper right", fontsize=8)
    lr = [r for r in records if r.get("state") in LANDING_STATES]
    if lr:
        t = np.array([r.get("sim_t", r.get("t", 0.0)) or 0.0 for r in lr])
        tko_ne = np.array(tko) if tko else np.zeros(2)
        true_err = [float(np.hypot(*(np.array(r["truth"][:2]) - tko_ne))) if "truth" in r else np.nan for r in lr]
        est_err = [r.get("error_m") if r.get("error_m") is not None else np.nan for r in lr]
        cons = [r["fix"]["consensus"] if "fix" in r else (r["nofix"]["consensus"] if "nofix" in r else np.nan)
                for r in lr]
        hgt = [r["truth"][2] if "truth" in r else np.nan for r in lr]
        ax2.plot(t, true_err, color="orange", label="true error (m)")
        ax2.plot(t, est_err, color="tab:blue", ls="--", label="estimated error (m)")
        ax2.plot(t, np.array(hgt) / 10.0, color="gray", label="height / 10 (m)")
        ax2.set_xlabel("time (s)")
        ax2.set_ylabel("m")
        ax3 = ax2.twinx()
        ax3.plot(t, cons, ".", color="green", ms=3, label="RANSAC consensus")
        ax3.axhline(0.3, color="green", ls=":", lw=1)
        ax3.set_ylim(0, 1.05)
        ax3.set_ylabel("consensus")
        ax2.legend(loc="upper right", fontsize=8)
        ax3.legend(loc="center right", fontsize=8)
    ax2.set_title(" → ".join(s for s in result.get("states", []) if s not in ("IDLE",))[:90], fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
