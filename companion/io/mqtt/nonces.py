"""The nonces of accepted commands, kept (and saved atomically) so that no signed command is accepted
twice, across restarts too."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
from pathlib import Path

from companion.errors import CommandRejected, GroundLinkError

_LOG = logging.getLogger("companion.io.mqtt")

MAX_SEEN_NONCES = 4096
"""Nonces remembered at most; beyond that the oldest are forgotten and the replay floor rises to them."""
NONCE_FILE_VERSION = 1


class NonceStore:
    """The nonces of accepted commands, each with its ts, and a floor below which every ts is refused.

    Invariant: every nonce ever accepted is listed or has ts ≤ floor, so no accepted command is
    accepted twice, whatever the clock does. Entries older than the replay window are pruned (the
    window refuses them anyway) and raise the floor to their ts; so does eviction beyond `capacity`.
    With a `path` the store is loaded from it and written to it atomically (`write`); an unreadable
    content starts with the floor at now + window, refusing every command signed before the start."""

    def __init__(self, path: Path | None, *, max_age_s: float, now: float, capacity: int = MAX_SEEN_NONCES,
                 logger: logging.Logger | None = None) -> None:
        self.path, self.max_age_s, self.capacity = path, max_age_s, capacity
        self._log = logger or _LOG
        self._seen: dict[str, float] = {}
        self.floor: float = -math.inf
        if path is not None:
            self._load(path, now)
            self.prune(now)

    @property
    def persistent(self) -> bool:
        """True when the nonces are kept in a file (they survive a restart)."""
        return self.path is not None

    def __len__(self) -> int:
        return len(self._seen)

    def _load(self, path: Path, now: float) -> None:
        what = f"mqtt.nonce_file {str(path)!r}"
        parent = path.parent
        if not parent.is_dir():
            raise GroundLinkError(f"{what}: directory {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise GroundLinkError(f"{what}: directory {str(parent)!r} is not writable by this user")
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return
        except OSError as e:
            raise GroundLinkError(f"{what}: cannot read: {e.strerror or e}") from None
        try:
            doc = json.loads(raw)
            if not isinstance(doc, dict) or doc.get("version") != NONCE_FILE_VERSION:
                raise ValueError("not a version 1 nonce file")
            floor, nonces = doc["floor"], doc["nonces"]
            if not (floor is None or isinstance(floor, int | float)) or not isinstance(nonces, dict) or \
                    not all(isinstance(t, int | float) and math.isfinite(t) for t in nonces.values()):
                raise ValueError("bad floor or nonces")
        except (ValueError, KeyError, RecursionError) as e:
            self.floor = now + self.max_age_s
            self._log.error("MQTT: %s is unreadable (%s); every command signed before %.0f is refused",
                            what, e, self.floor)
            return
        self.floor = -math.inf if floor is None else float(floor)
        self._seen = {str(n): float(t) for n, t in nonces.items()}

    def check(self, nonce: str, ts: float | None) -> None:
        """Raise CommandRejected (kind ``replay``) when this nonce, or a ts this old, may have been
        accepted before."""
        if nonce in self._seen:
            raise CommandRejected(f"nonce {nonce} was used before (a replay)", "replay")
        if ts is not None and ts <= self.floor:
            raise CommandRejected(f"ts {ts:.0f} is not after {self.floor:.0f}, the oldest nonce still "
                                  "remembered (a possible replay)", "replay")

    def add(self, nonce: str, ts: float | None, now: float) -> None:
        """Remember an accepted nonce (with its ts; without one, with now), then prune."""
        self._seen[nonce] = now if ts is None else ts
        self.prune(now)

    def prune(self, now: float) -> None:
        """Forget nonces whose ts left the replay window, and the oldest beyond capacity."""
        limit = now - self.max_age_s
        gone = [n for n, t in self._seen.items() if t < limit]
        excess = len(self._seen) - len(gone) - self.capacity
        if excess > 0:
            cut = sorted(t for t in self._seen.values() if t >= limit)[excess - 1]
            gone += [n for n, t in self._seen.items() if limit <= t <= cut]
        for n in gone:
            self.floor = max(self.floor, self._seen.pop(n))

    def snapshot(self) -> bytes:
        """The file's content now (taken on the event loop; `write` it from any thread)."""
        floor = None if self.floor == -math.inf else self.floor
        return json.dumps({"version": NONCE_FILE_VERSION, "floor": floor, "nonces": self._seen},
                          separators=(",", ":")).encode()

    def write(self, data: bytes) -> None:
        """Replace the file atomically (temporary file, fsync, rename, fsync of the directory)."""
        if self.path is None:
            return
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        with contextlib.suppress(OSError):  # not every file system lets a directory be fsynced
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
