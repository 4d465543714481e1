"""`companion run --config FILE`: the service entry point on the companion computer.

Wires the real adapters (MAVSDK vehicle, OpenCV camera, SF30 or DISTANCE_SENSOR rangefinder, optional
MQTT ground link) to the app; tells systemd READY once the autopilot link is up and feeds its watchdog
while the control loop steps or waits in a bounded wait (connect, a mode change). SIGTERM mid-landing
hands the vehicle to the autopilot's LAND (repeated until HEARTBEAT shows it, at most
companion.app.STOP_HANDOFF_S), then exits 0. A bad configuration or calibration file, or an adapter
that cannot be set up, ends it with one line on stderr and exit code 1 (no traceback); secrets never
reach the log.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from companion.app import App, NewestFrame
from companion.config import Config, ConfigError, load_config
from companion.errors import CompanionError
from companion.ports import Rangefinder
from companion.redact import redact_logging, redact_text, secret_values
from companion.vision.camera import CalibrationError, CameraModel, load_camera

log = logging.getLogger("companion")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


async def serve(cfg: Config, camera_model: CameraModel) -> int:
    """Run the app on the real adapters until it stops; the exit code (0, or 1 after an error)."""
    from companion.io import sdnotify
    from companion.io.capture import OpenCVCamera
    from companion.io.mavlink_rangefinder import MavlinkRangefinder
    from companion.io.mavsdk_vehicle import MavsdkVehicle
    from companion.io.sf30 import SF30Rangefinder
    from companion.vision.camera import calibration_hash
    from companion.vision.localizer import Localizer

    vehicle = MavsdkVehicle(cfg.vehicle)
    camera = OpenCVCamera(cfg.camera)
    rangefinder: Rangefinder = SF30Rangefinder(cfg.rangefinder) if cfg.rangefinder.kind == "sf30" \
        else MavlinkRangefinder(vehicle, cfg.rangefinder)
    link: Any = None
    if cfg.mqtt.enabled:
        from companion.io.mqtt import GroundLink
        link = GroundLink(cfg.mqtt)
    store = Path(cfg.teach.store_dir) / "teach.sqlite"
    records = Path(cfg.record.dir) / time.strftime("%Y%m%d-%H%M%S")
    app = App(cfg, vehicle=vehicle, frames=NewestFrame(camera), rangefinder=rangefinder,
              localizer=Localizer(camera_model, cfg.vision), store_path=store,
              calibration_hash=calibration_hash(camera_model), record_dir=records, ground_link=link,
              watchdog=sdnotify.notify_watchdog, ready=lambda: sdnotify.notify_ready("autopilot connected"))
    loop = asyncio.get_running_loop()
    stopping = asyncio.Event()

    def on_term() -> None:
        if not stopping.is_set():
            stopping.set()
            log.warning("SIGTERM: handing any landing to the autopilot's LAND, then exiting")
            sdnotify.notify_stopping()
            app.request_stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, on_term)
    code = 0
    try:
        result = await app.run()
        log.info("stopped in %s", result.final_state)
    except* CompanionError as eg:
        for e in eg.exceptions:
            log.error("%s", e)
        code = 1
    finally:
        with contextlib.suppress(CompanionError, TimeoutError):
            await vehicle.close()
        await camera.close()
        await rangefinder.close()
    return code


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 1
    secrets = secret_values(cfg)
    redact_logging(secrets)
    try:
        camera_model = load_camera(cfg.camera.calibration)
    except CalibrationError as e:
        print(f"companion run: camera.calibration: {e}", file=sys.stderr)
        return 1
    try:
        return asyncio.run(serve(cfg, camera_model))
    except CompanionError as e:  # an adapter that could not be set up (the app's own errors are logged)
        print(f"companion run: {redact_text(str(e), secrets)}", file=sys.stderr)
        return 1
