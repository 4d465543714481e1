"""Camera capture with OpenCV (the `Camera` port).

`CameraConfig.source` selects what is opened (see `parse_source`): a V4L2 device index ("0") or
path ("/dev/video0"), a GStreamer pipeline (any text containing "!", ending in an appsink; needs an
OpenCV built with GStreamer), a video file, or a folder of images (read in name order).

A reader thread grabs frames as fast as the source delivers them, stamps each with
``time.monotonic()`` right after the grab returns (before decoding), converts it to 8-bit
monochrome and keeps only the newest one: a slow consumer skips frames, it never works through a
backlog. Files and folders are paced at ``CameraConfig.fps`` like a camera and end the iteration
when they are exhausted. A live source that delivers no frame for ``reconnect_s`` is released and
reopened (and reopening is retried every ``reconnect_s``); the iterator raises `SensorError` when
no frame at all arrived for ``stall_timeout_s`` (iterate again to resume; the reader keeps
trying). Every ``summary_s`` one log line reports the capture rate, delivered rate, drops and the
capture-to-delivery latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.config import CameraConfig
from companion.errors import SensorError
from companion.redact import redact_urls
from companion.types import Frame

_LOG = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"})
JOIN_TIMEOUT_S = 2.0
"""Time close() waits for the reader thread (a grab blocked inside a driver cannot be interrupted)."""
RETRY_IDLE_S = 0.005
"""Pause after a failed grab before the next one, so a dead source does not spin a core."""

SourceKind = Literal["index", "device", "gstreamer", "file", "folder"]


@dataclass(frozen=True, slots=True)
class CameraSource:
    """What `CameraConfig.source` names."""

    kind: SourceKind
    value: str | int

    @property
    def finite(self) -> bool:
        """Files and folders end; cameras do not."""
        return self.kind in ("file", "folder")

    def __str__(self) -> str:
        """Shown in logs: a URL's password (rtsp://user:pass@... in a pipeline) is replaced by ***."""
        return redact_urls(f"{self.kind}:{self.value}")


def parse_source(source: str) -> CameraSource:
    """Classify a source string; a file or folder that does not exist is refused at once."""
    s = source.strip()
    if not s:
        raise SensorError("camera.source is empty")
    if s.isdigit():
        return CameraSource("index", int(s))
    if "!" in s:
        return CameraSource("gstreamer", s)
    if s.startswith("/dev/"):
        return CameraSource("device", s)
    p = Path(s)
    if p.is_dir():
        return CameraSource("folder", str(p))
    if p.is_file():
        return CameraSource("file", str(p))
    raise SensorError(f"camera.source {redact_urls(source)!r}: no such file, folder or device "
                      "(give a device index, /dev/videoN, a GStreamer pipeline, a video file or an image folder)")


def to_mono(image: Any) -> NDArray[np.uint8] | None:
    """8-bit single-channel view of a captured image (BGR, BGRA, grey, 16-bit grey); None if unusable."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        return None
    img = image
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        return None
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)  # type: ignore[return-value]
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)  # type: ignore[return-value]
    return None


class Grabber(Protocol):
    """The part of cv2.VideoCapture the reader uses; tests and the folder reader implement it too."""

    def isOpened(self) -> bool: ...  # OpenCV's spelling

    def grab(self) -> bool: ...

    def retrieve(self) -> tuple[bool, Any]: ...

    def release(self) -> None: ...


class FolderGrabber:
    """Images of a folder in name order, through the Grabber interface."""

    def __init__(self, folder: str | Path) -> None:
        self.paths: Sequence[Path] = sorted(p for p in Path(folder).iterdir()
                                            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        self._i = -1
        self.finished = False

    def isOpened(self) -> bool:
        return bool(self.paths)

    def grab(self) -> bool:
        self._i += 1
        if self._i >= len(self.paths):
            self.finished = True
            return False
        return True

    def retrieve(self) -> tuple[bool, Any]:
        img = cv2.imread(str(self.paths[self._i]), cv2.IMREAD_UNCHANGED)
        return img is not None, img

    def release(self) -> None:
        self._i = len(self.paths)


def _source_finished(cap: Any) -> bool:
    """After a failed grab on a file or folder: is it the end (rather than a bad frame)?"""
    if isinstance(cap, FolderGrabber):
        return cap.finished
    get = getattr(cap, "get", None)
    if get is None:
        return True
    n, pos = get(cv2.CAP_PROP_FRAME_COUNT), get(cv2.CAP_PROP_POS_FRAMES)
    return bool(n <= 0 or pos >= n - 0.5)


def open_source(source: CameraSource, config: CameraConfig) -> Grabber:
    """Open a source with OpenCV (or the folder reader) and apply the requested size and rate."""
    if source.kind == "folder":
        return FolderGrabber(str(source.value))
    if source.kind == "gstreamer":
        cap = cv2.VideoCapture(str(source.value), cv2.CAP_GSTREAMER)
    elif source.kind in ("index", "device"):
        api = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
        cap = cv2.VideoCapture(source.value, api)
    else:
        cap = cv2.VideoCapture(str(source.value))
    if cap.isOpened() and source.kind in ("index", "device"):
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # keep the driver queue short: newest frame wins
        if config.width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width_px)
        if config.height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height_px)
        cap.set(cv2.CAP_PROP_FPS, config.fps)
    return cap


def _gstreamer_hint(source: CameraSource) -> str:
    if source.kind != "gstreamer":
        return ""
    info = cv2.getBuildInformation()
    line = next((ln for ln in info.splitlines() if "GStreamer" in ln), "")
    return "" if "YES" in line else " (this OpenCV is built without GStreamer)"


@dataclass
class _ReaderState:
    """What the capture thread carries from one turn to the next."""

    next_open: float
    last_good: float
    next_due: float
    cap: Grabber | None = None
    open_failing: bool = False
    seq: int = 0


@dataclass
class _Stats:
    captured: int = 0
    bad_frames: int = 0
    reconnects: int = 0
    thread_failures: int = 0


class OpenCVCamera:
    """A camera (or a file standing in for one) as an async iterator of monochrome `Frame`s.

    `opener` replaces `open_source` (tests inject fake grabbers through it). One consumer iterates
    `frames()`; `close()` stops the reader thread and releases the device.
    """

    def __init__(self, config: CameraConfig, *, logger: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 opener: Callable[[CameraSource, CameraConfig], Grabber] | None = None) -> None:
        self._cfg = config
        self.source = parse_source(config.source)
        self._log = logger or _LOG
        self._clock = clock
        self._opener = opener or open_source
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._finished = False
        self._failed = False  # the reader thread ended on an unexpected error (frames() restarts it)
        self._open_error: str | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._closed = False
        self._iterating = False
        self.stats = _Stats()
        self.delivered = 0
        self._last_arrival_t = clock()

    # ---- reader thread ----
    def _notify(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is None or wake is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(wake.set)

    def _open(self) -> Grabber | None:
        try:
            cap = self._opener(self.source, self._cfg)
        except (cv2.error, OSError, ValueError) as e:
            self._log.warning("camera %s: cannot open: %s", self.source, e)
            return None
        if not cap.isOpened():
            cap.release()
            return None
        return cap

    def _reader(self) -> None:
        """The capture thread: open (and reopen) the source, grab at the frame rate, keep the newest."""
        st = _ReaderState(next_open=-math.inf, last_good=self._clock(), next_due=self._clock())
        try:
            while not self._stop.is_set():
                if not self._read_once(st):
                    break
        except Exception:  # the thread must report, not vanish silently
            self._log.exception("camera %s: reader thread failed", self.source)
            self.stats.thread_failures += 1
            self._failed = True
        finally:
            if st.cap is not None:
                with contextlib.suppress(cv2.error):
                    st.cap.release()
            self._finished = True
            self._notify()

    def _read_once(self, st: _ReaderState) -> bool:
        """One turn of the capture thread: (re)open when closed, else grab one frame. False: stop."""
        cfg, clock, log = self._cfg, self._clock, self._log
        period = 1.0 / cfg.fps if self.source.finite else 0.0
        now = clock()
        if st.cap is None:
            opened = self._reopen(st, now)
            if opened != "open":
                return opened == "retry"
        if period:
            wait = st.next_due - clock()
            if wait > 0 and self._stop.wait(wait):
                return False
        cap = st.cap
        assert cap is not None  # opened above
        ok = cap.grab()
        t = clock()
        if not ok:
            if self.source.finite and _source_finished(cap):
                log.info("camera %s: end of source after %d frames", self.source, st.seq)
                return False
            if t - st.last_good > cfg.reconnect_s:
                log.warning("camera %s: no frame for %.1f s; reopening", self.source, t - st.last_good)
                cap.release()
                st.cap = None
                self.stats.reconnects += 1
                st.next_open = t  # reopen at once, then every reconnect_s while it fails
                st.last_good = t
                return True
            self._stop.wait(RETRY_IDLE_S)
            return True
        ok, img = cap.retrieve()
        mono = to_mono(img) if ok else None
        if mono is None:
            self.stats.bad_frames += 1
            return True
        st.last_good = t
        st.next_due = max(st.next_due + period, t) if period else t
        with self._lock:
            self._latest = Frame(t=t, image=mono, seq=st.seq)
        st.seq += 1
        self.stats.captured += 1
        self._notify()
        return True

    def _reopen(self, st: _ReaderState, now: float) -> str:
        """Open the source when it is time to try: "open" (grab now), "retry" (later) or "stop" (a finite
        source that cannot be opened)."""
        cfg, clock, log = self._cfg, self._clock, self._log
        if now < st.next_open:
            self._stop.wait(min(st.next_open - now, 0.1))
            return "retry"
        st.cap = self._open()
        if st.cap is None:
            st.next_open = clock() + cfg.reconnect_s
            if not st.open_failing:
                log.warning("camera %s: cannot open%s; retrying every %.1f s", self.source,
                            _gstreamer_hint(self.source), cfg.reconnect_s)
                st.open_failing = True
            if self.source.finite:
                self._open_error = f"camera {self.source}: cannot open (no readable images or video)"
                return "stop"
            return "retry"
        log.info("camera %s: open", self.source)
        st.open_failing = False
        st.last_good = clock()
        return "open"

    def _start(self) -> None:
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            self._loop, self._wake = loop, asyncio.Event()
        if self._thread is not None and not self._thread.is_alive() and self._failed and not self.source.finite:
            # the reader died of an unexpected error: a live camera is opened again by a new reader
            self._log.warning("camera %s: restarting the reader after its failure", self.source)
            self._thread, self._finished, self._failed = None, False, False
        if self._thread is None:
            self._thread = threading.Thread(target=self._reader, name=f"camera-{self.source.kind}", daemon=True)
            self._thread.start()

    # ---- the port ----
    async def frames(self) -> AsyncIterator[Frame]:
        """Newest frame as it arrives; ends with a finite source; SensorError after stall_timeout_s."""
        if self._closed:
            return
        if self._iterating:
            raise SensorError("camera: frames() is already being iterated")
        self._iterating = True
        self._start()
        assert self._wake is not None
        cfg = self._cfg
        last_seq = -1
        stalled_warned = False
        self._last_arrival_t = self._clock()
        summary_t, summary_counts = self._clock(), (self.stats.captured, self.delivered)
        latency_sum, latency_max, latency_n = 0.0, 0.0, 0
        try:
            while not self._closed:
                self._wake.clear()
                with self._lock:
                    frame = self._latest
                if frame is not None and frame.seq > last_seq:
                    now = self._clock()
                    last_seq = frame.seq
                    self._last_arrival_t = now
                    if stalled_warned:
                        self._log.info("camera %s: frames again", self.source)
                        stalled_warned = False
                    lat = now - frame.t
                    latency_sum, latency_n = latency_sum + lat, latency_n + 1
                    latency_max = max(latency_max, lat)
                    self.delivered += 1
                    if now - summary_t >= cfg.summary_s:
                        dt = now - summary_t
                        cap_n, del_n = self.stats.captured - summary_counts[0], self.delivered - summary_counts[1]
                        self._log.info("camera %s: %.1f fps captured, %.1f fps delivered, %d dropped, "
                                       "latency mean %.1f ms max %.1f ms, %d reconnects", self.source,
                                       cap_n / dt, del_n / dt, max(0, cap_n - del_n),
                                       1e3 * latency_sum / latency_n, 1e3 * latency_max, self.stats.reconnects)
                        summary_t, summary_counts = now, (self.stats.captured, self.delivered)
                        latency_sum, latency_max, latency_n = 0.0, 0.0, 0
                    yield frame
                    continue
                if self._finished:
                    if self._open_error:
                        raise SensorError(self._open_error)
                    return
                waited = self._clock() - self._last_arrival_t
                if waited >= cfg.stall_timeout_s:
                    raise SensorError(f"camera {self.source}: no frame for {waited:.1f} s")
                if waited >= cfg.reconnect_s and not stalled_warned:
                    self._log.warning("camera %s: no frame for %.1f s", self.source, waited)
                    stalled_warned = True
                timeout = min(cfg.stall_timeout_s - waited, cfg.reconnect_s)
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(max(timeout, 1e-3)):
                        await self._wake.wait()
        finally:
            self._iterating = False

    async def close(self) -> None:
        """Stop the reader thread and release the source."""
        self._closed = True
        self._stop.set()
        if self._wake is not None:
            self._wake.set()
        thread = self._thread
        if thread is not None and thread.is_alive():
            await asyncio.to_thread(thread.join, JOIN_TIMEOUT_S)
            if thread.is_alive():
                self._log.warning("camera %s: reader thread still blocked in the driver after %.1f s",
                                  self.source, JOIN_TIMEOUT_S)
