"""Horizontal step response to GUIDED velocity setpoints: ArduCopter SITL against the built-in simulator.

    ARDUPILOT_SITL=/path/to/arducopter python -m sitl_tests.step_response --out runs/step_response

Both vehicles hover at `--height` m in GUIDED; the setpoint steps 0 -> `step` m/s north, holds, and back
to 0, for each step size. The velocity is the true one (SITL's SIM_STATE, the simulator's own state).
Prints delay (10 %), time to 50 %, rise time (10-90 %), overshoot, and settling (within 5 %) for every
step, writes the samples as CSV and, with matplotlib, one figure per step.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.sim.vehicle import SimVehicle, VehicleParams
from companion.sim.wind import GpsDrift, Wind
from companion.types import FlightMode

SETPOINT_HZ = 20.0
PRE_S = 2.0
HOLD_S = 6.0
MASK_VEL_YAWRATE = 1 | 2 | 4 | 64 | 128 | 256 | 1024


@dataclass
class Trace:
    """Samples of one step: time since the step (s), setpoint and velocity north (m/s)."""

    name: str
    step: float
    t: list[float]
    sp: list[float]
    v: list[float]


@dataclass
class StepFigures:
    delay_s: float  # to 10 % of the step
    t50_s: float
    rise_s: float  # 10 % -> 90 %
    overshoot: float  # fraction of the step
    settle_s: float  # stays within 5 % of the step from here on


def figures(tr: Trace) -> StepFigures:
    """Step-response figures of the rising edge (the part of the trace while the setpoint is `step`)."""
    t = np.asarray(tr.t)
    v = np.asarray(tr.v) / tr.step
    on = (t >= 0.0) & (t <= HOLD_S)
    t, v = t[on], v[on]

    def first(level: float) -> float:
        idx = np.nonzero(v >= level)[0]
        return float(t[idx[0]]) if idx.size else math.nan

    t10, t50, t90 = first(0.1), first(0.5), first(0.9)
    out = np.nonzero(np.abs(v - 1.0) > 0.05)[0]
    settle = float(t[out[-1] + 1]) if out.size and out[-1] + 1 < t.size else (0.0 if not out.size else math.nan)
    return StepFigures(t10, t50, t90 - t10, max(0.0, float(v.max()) - 1.0), settle)


# ---------------------------------------------------------------------------------------------------- the simulator
def sim_trace(step: float, height_m: float, params: VehicleParams | None = None, dt: float = 0.01) -> Trace:
    """The built-in simulated vehicle (no wind, no drift): hover at height_m in GUIDED, then the step."""
    v = SimVehicle(wind=Wind(0.0, 0.0, 0.0, 0), drift=GpsDrift(0.0, 45.0, 0, jitter_m=0.0), params=params,
                   seed=0)
    v.p.imu_noise_rad = 0.0
    v.arm()
    v.set_mode(FlightMode.GUIDED)
    sp_period = 1.0 / SETPOINT_HZ
    next_sp = 0.0

    def fly(seconds: float, north: float, vz: float = 0.0, rec: Trace | None = None, t0: float = 0.0) -> None:
        nonlocal next_sp
        end = v.t + seconds
        while v.t < end - 1e-9:
            if v.t >= next_sp - 1e-9:
                v.command_velocity(north, 0.0, vz, 0.0)
                next_sp += sp_period
            v.advance(dt, substep=dt)
            if rec is not None:
                rec.t.append(v.t - t0)
                rec.sp.append(north)
                rec.v.append(float(v.vel[0]))

    while v.height_above_ground() < height_m - 0.02:
        fly(0.05, 0.0, -0.5)
    fly(4.0, 0.0, 0.0)
    tr = Trace("sim", step, [], [], [])
    t_step = v.t + PRE_S
    fly(PRE_S, 0.0, rec=tr, t0=t_step)
    fly(HOLD_S, step, rec=tr, t0=t_step)
    fly(HOLD_S, 0.0, rec=tr, t0=t_step)
    return tr


# ---------------------------------------------------------------------------------------------------- SITL
async def sitl_traces(binary: Path, steps: list[float], height_m: float, speedup: float) -> list[Trace]:
    """ArduCopter SITL (no wind): GUIDED takeoff to height_m, then each step, setpoints from the test link."""
    from sitl_tests.gcs_link import MAV, GcsLink
    from sitl_tests.landing_rig import SimClock
    from sitl_tests.launcher import DEFAULT_PARAMS, SitlConfig, SitlProcess, free_udp_port

    gcs_port = free_udp_port()
    proc = SitlProcess(SitlConfig(binary=binary, speedup=speedup, param_files=[DEFAULT_PARAMS],
                                  serials={1: f"udpclient:127.0.0.1:{gcs_port}"})).start()
    gcs = GcsLink(gcs_port)
    clock = SimClock(gcs, lambda: speedup)
    samples: list[tuple[float, float]] = []  # (SITL time, true velocity north)
    try:
        await gcs.wait_heartbeat(60.0)
        await gcs.set_message_rate(108, 50.0, "SIM_STATE")
        await gcs.set_message_rate(32, 50.0, "LOCAL_POSITION_NED")
        await gcs.set_message_rate(33, 10.0, "GLOBAL_POSITION_INT")
        await gcs.arm("GUIDED")
        await gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m, what="takeoff")

        async def record() -> None:
            async with gcs.subscription("SIM_STATE", size=256) as q:
                while True:
                    msg = await q.get()
                    samples.append((clock(), float(msg.vn)))

        rec = asyncio.get_running_loop().create_task(record())

        async def hold(seconds: float, north: float) -> None:
            end = clock() + seconds
            while clock() < end:
                gcs.send("set_position_target_local_ned", int(clock() * 1000) & 0xFFFFFFFF, 1, 1,
                         MAV.MAV_FRAME_LOCAL_NED, MASK_VEL_YAWRATE, 0, 0, 0, north, 0, 0, 0, 0, 0, 0, 0)
                await asyncio.sleep(1.0 / SETPOINT_HZ / speedup)

        t_up = time.monotonic()
        while True:
            gp = gcs.latest.get("GLOBAL_POSITION_INT")
            if gp is not None and gp.relative_alt / 1000.0 > height_m - 0.05:
                break
            if time.monotonic() - t_up > 60:
                raise RuntimeError("takeoff did not reach the hover height")
            await asyncio.sleep(0.05)
        await hold(6.0, 0.0)
        out: list[Trace] = []
        for step in steps:
            t_step = clock() + PRE_S
            n0 = len(samples)
            await hold(PRE_S, 0.0)
            await hold(HOLD_S, step)
            await hold(HOLD_S, 0.0)
            seg = samples[n0:]
            out.append(Trace("sitl", step, [t - t_step for t, _ in seg], [step if 0 <= t - t_step < HOLD_S else 0.0
                                                                         for t, _ in seg], [v for _, v in seg]))
        rec.cancel()
        return out
    finally:
        gcs.close()
        proc.stop()


# ---------------------------------------------------------------------------------------------------- report
def read_trace(path: Path, name: str, step: float) -> Trace:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))[1:]
    return Trace(name, step, [float(r[0]) for r in rows], [float(r[1]) for r in rows], [float(r[2]) for r in rows])


def write(out: Path, traces: list[Trace]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for tr in traces:
        with open(out / f"{tr.name}_{tr.step:g}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "setpoint_m_s", "v_north_m_s"])
            w.writerows(zip(tr.t, tr.sp, tr.v, strict=True))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    for step in sorted({tr.step for tr in traces}):
        fig, ax = plt.subplots(figsize=(7, 4))
        for tr in (t for t in traces if t.step == step):
            ax.plot(tr.t, tr.v, label=tr.name)
        first = next(t for t in traces if t.step == step)
        ax.step(first.t, first.sp, "k--", where="post", label="setpoint", lw=0.8)
        ax.set_xlabel("time since the step (s)")
        ax.set_ylabel("velocity north (m/s)")
        ax.set_title(f"GUIDED velocity step {step:g} m/s")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"step_{step:g}.png", dpi=110)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=float, nargs="+", default=[1.0, 0.3], help="step sizes (m/s)")
    ap.add_argument("--height", type=float, default=1.0, help="hover height (m)")
    ap.add_argument("--speedup", type=float, default=1.0, help="SITL speedup")
    ap.add_argument("--sitl", type=Path, default=None, help="SITL binary (default: $ARDUPILOT_SITL; none: sim only)")
    ap.add_argument("--sitl-csv", type=Path, default=None,
                    help="folder of an earlier run: take the SITL traces from its CSV files instead of flying")
    ap.add_argument("--out", type=Path, default=Path("runs/step_response"))
    args = ap.parse_args(argv)
    from sitl_tests.launcher import sitl_binary

    binary = args.sitl or sitl_binary()
    traces = [sim_trace(s, args.height) for s in args.steps]
    if args.sitl_csv is not None:
        traces += [read_trace(args.sitl_csv / f"sitl_{s:g}.csv", "sitl", s) for s in args.steps]
    elif binary is not None:
        traces += asyncio.run(sitl_traces(binary, args.steps, args.height, args.speedup))
    write(args.out, traces)
    print(f"{'source':6} {'step':>5} {'delay':>6} {'t50':>6} {'rise':>6} {'overshoot':>9} {'settle':>6}")
    for tr in traces:
        f = figures(tr)
        print(f"{tr.name:6} {tr.step:5.2f} {f.delay_s:6.2f} {f.t50_s:6.2f} {f.rise_s:6.2f} "
              f"{100 * f.overshoot:8.1f}% {f.settle_s:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
