"""Crash-safe persistent keyframe store (SQLite in WAL mode).

Every keyframe is committed the moment it is taken, so a companion restart mid-flight loses nothing.
Loading validates everything — schema version, camera calibration hash, per-keyframe checksums, array
shapes and finiteness — and refuses a corrupt or foreign store with a StoreError naming the problem.
This is the one core module that touches the disk.

The meta values (`ground`, the takeoff point the landing aims at; `complete`; `landing_active`;
`calibration_hash`; ...) are covered by one checksum over all of them, kept in the meta row
`meta_checksum` and rewritten in the same transaction as every meta write. It is checked on open and
on every meta read, so an edited, added or removed meta value is refused instead of moving the landing
target. Stores of schema 1 (older companions) have no meta checksum: they are refused, not migrated,
since signing their meta now would vouch for values nobody checked; clear the teach (the MQTT
`clear-teach` command, or delete the file) and the next takeoff teaches a new one.
"""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import StoreError
from companion.teach.model import KeyframeInfo

STORE_SCHEMA = 2  # 2: meta covered by meta_checksum
_META_CHECKSUM = "meta_checksum"
_INFO_FIELDS = ("index", "height_m", "roll", "pitch", "yaw", "north", "east", "down", "t")


@dataclass(frozen=True)
class StoredKeyframe:
    """A keyframe with its image and features, exactly as recorded."""

    info: KeyframeInfo
    image: NDArray[np.uint8]
    px: NDArray[np.float32]  # (N,2) keypoints in the virtual pinhole image
    rays: NDArray[np.float32]  # (N,3) unit rays, camera frame
    ground: NDArray[np.float64]  # (N,2) ground points in the keyframe's level heading frame
    descriptors: NDArray[np.uint8]  # (N,32) ORB descriptors


def _checksum(info_json: str, blobs: list[bytes]) -> str:
    h = hashlib.sha256(info_json.encode())
    for b in blobs:
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def _meta_checksum(meta: dict[str, str]) -> str:
    """Checksum over every meta key and value (except the checksum itself), in key order."""
    parts = [x.encode() for k in sorted(meta) if k != _META_CHECKSUM for x in (k, meta[k])]
    return _checksum("meta", parts)


def _verified_meta(path: Path, rows: list[tuple[str, str]]) -> dict[str, str]:
    """The meta rows as a dict, without the checksum row; StoreError if the checksum is absent or wrong."""
    meta = {str(k): str(v) for k, v in rows}
    recorded = meta.pop(_META_CHECKSUM, None)
    if recorded is None:
        raise StoreError(f"{path}: meta checksum missing (corrupt store)")
    if recorded != _meta_checksum(meta):
        raise StoreError(f"{path}: meta checksum mismatch: a meta value ({', '.join(sorted(meta))}) was "
                         "changed, added or removed outside the store (corrupt store)")
    return meta


def _check_meta(p: Path, rows: list[tuple[str, str]], calibration_hash: str | None) -> None:
    """Schema version, meta checksum and (when given) calibration of a store being opened."""
    raw = {str(k): str(v) for k, v in rows}
    try:
        version = int(raw.get("schema_version", "-1"))
    except ValueError:
        version = -1
    if version < 1:
        raise StoreError(f"{p}: missing or invalid schema_version")
    if version > STORE_SCHEMA:
        raise StoreError(f"{p}: schema_version {version} is newer than this software ({STORE_SCHEMA})")
    if version == 1 and _META_CHECKSUM not in raw:
        raise StoreError(f"{p}: keyframe store of schema 1 (an older companion) has no meta checksum and is "
                         "refused: clear the teach (MQTT clear-teach, or delete the file) and teach again "
                         "on the next takeoff")
    meta = _verified_meta(p, rows)
    if calibration_hash is not None and meta.get("calibration_hash") != calibration_hash:
        raise StoreError(f"{p}: recorded with another camera calibration "
                         f"({meta.get('calibration_hash', '?')[:12]} != {calibration_hash[:12]})")


class KeyframeStore:
    """One teach pass (one flight) in one SQLite file.

    The app uses one store from its event loop and from worker threads (the teach chain): a lock keeps
    each transaction and each read of the meta whole, so a meta write from the loop never lands inside
    another thread's transaction, and a read never sees a value without its checksum."""

    def __init__(self, path: str | Path, conn: sqlite3.Connection) -> None:
        self.path = Path(path)
        self._conn = conn
        self._lock = threading.RLock()

    # ---- opening ------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, calibration_hash: str, flight_id: str, vision_hash: str = "") -> KeyframeStore:
        """Start a new store (an existing file at `path` is replaced atomically only once the new one exists)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".new")
        for f in (tmp, Path(str(tmp) + "-wal"), Path(str(tmp) + "-shm")):
            f.unlink(missing_ok=True)
        conn = sqlite3.connect(tmp, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        conn.execute("CREATE TABLE keyframes (idx INTEGER PRIMARY KEY, info TEXT NOT NULL, image BLOB NOT NULL,"
                     " px BLOB NOT NULL, rays BLOB NOT NULL, ground BLOB NOT NULL, desc BLOB NOT NULL,"
                     " checksum TEXT NOT NULL)")
        meta = {"schema_version": str(STORE_SCHEMA), "calibration_hash": calibration_hash,
                "vision_hash": vision_hash, "flight_id": flight_id, "complete": "0", "landing_active": "0"}
        meta[_META_CHECKSUM] = _meta_checksum(meta)
        conn.executemany("INSERT INTO meta VALUES (?, ?)", list(meta.items()))
        conn.close()
        for suffix in ("-wal", "-shm"):
            Path(str(p) + suffix).unlink(missing_ok=True)
        tmp.replace(p)
        return cls.open(p, calibration_hash)

    @classmethod
    def open(cls, path: str | Path, calibration_hash: str | None = None) -> KeyframeStore:
        """Open an existing store, checking its version, its meta checksum and (when given) its camera
        calibration. Schema 1 stores (no meta checksum) are refused: see the module docstring."""
        p = Path(path)
        if not p.is_file():
            raise StoreError(f"{p}: no keyframe store")
        try:
            conn = sqlite3.connect(p, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as e:
            raise StoreError(f"{p}: cannot open the keyframe store ({e})") from None
        try:
            try:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                rows = conn.execute("SELECT key, value FROM meta").fetchall()
            except sqlite3.DatabaseError as e:
                raise StoreError(f"{p}: not a keyframe store ({e})") from None
            _check_meta(p, rows, calibration_hash)
        except BaseException:
            conn.close()
            raise
        return cls(p, conn)

    def close(self) -> None:
        """Close the SQLite connection (everything written is already committed)."""
        with self._lock:
            self._conn.close()

    # ---- meta ---------------------------------------------------------------------------------------
    def _all_meta(self) -> dict[str, str]:
        try:
            with self._lock:
                rows = self._conn.execute("SELECT key, value FROM meta").fetchall()
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{self.path}: meta table unreadable ({e})") from None
        return _verified_meta(self.path, rows)

    def meta(self, key: str) -> str | None:
        """One meta value (None if absent), after checking the checksum over all meta values."""
        return self._all_meta().get(key)

    def set_meta(self, key: str, value: str) -> None:
        """Set one meta value and the meta checksum in one transaction.

        The existing meta is checked first: a store edited behind its back is refused, not re-signed."""
        if key == _META_CHECKSUM:
            raise StoreError(f"{self.path}: meta key {_META_CHECKSUM!r} is reserved for the store")
        if not isinstance(key, str) or not isinstance(value, str):
            raise StoreError(f"{self.path}: meta {key!r}: key and value must be strings, got "
                             f"{type(key).__name__} and {type(value).__name__}")
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                meta = self._all_meta()
                meta[key] = value
                self._conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))
                self._conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                                   (_META_CHECKSUM, _meta_checksum(meta)))
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    @property
    def complete(self) -> bool:
        """The teach pass finished (its keyframes chained to the ground anchor)."""
        return self.meta("complete") == "1"

    # ---- keyframes ----------------------------------------------------------------------------------
    def add(self, kf: StoredKeyframe) -> None:
        """Persist one keyframe durably (one transaction, fsynced by SQLite)."""
        ok, png = cv2.imencode(".png", kf.image)
        if not ok:
            raise StoreError(f"keyframe {kf.info.index}: image could not be encoded")
        info_json = json.dumps({f: getattr(kf.info, f) for f in _INFO_FIELDS}
                               | {"anchor_n": kf.info.anchor_n, "anchor_e": kf.info.anchor_e,
                                  "chained": kf.info.chained}, sort_keys=True)
        blobs = [png.tobytes(), np.ascontiguousarray(kf.px, np.float32).tobytes(),
                 np.ascontiguousarray(kf.rays, np.float32).tobytes(),
                 np.ascontiguousarray(kf.ground, np.float64).tobytes(),
                 np.ascontiguousarray(kf.descriptors, np.uint8).tobytes()]
        with self._lock:
            self._conn.execute("INSERT OR REPLACE INTO keyframes VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                               (kf.info.index, info_json, *blobs, _checksum(info_json, blobs)))

    def update_anchors(self, anchors: list[tuple[int, float, float, bool]]) -> None:
        """Record chained offsets from the ground anchor (index, north, east, chained) of keyframes, in one
        transaction (their checksums recomputed).

        Only the metadata changes: the stored blobs are checked and re-hashed, not decoded."""
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                for index, anchor_n, anchor_e, chained in anchors:
                    if not (math.isfinite(anchor_n) and math.isfinite(anchor_e)):
                        raise StoreError(f"keyframe {index}: non-finite anchor offset")
                    row = self._conn.execute("SELECT info, image, px, rays, ground, desc, checksum FROM keyframes"
                                             " WHERE idx = ?", (index,)).fetchone()
                    if row is None:
                        raise StoreError(f"keyframe {index} not in the store")
                    info_json, *blobs_raw, checksum = row
                    blobs = [bytes(b) for b in blobs_raw]
                    if _checksum(info_json, blobs) != checksum:
                        raise StoreError(f"{self.path}: keyframe {index}: checksum mismatch (corrupt store)")
                    try:
                        d = json.loads(info_json)
                    except ValueError as e:
                        raise StoreError(f"{self.path}: keyframe {index}: bad metadata ({e})") from None
                    d.update(anchor_n=float(anchor_n), anchor_e=float(anchor_e), chained=bool(chained))
                    new_json = json.dumps(d, sort_keys=True)
                    self._conn.execute("UPDATE keyframes SET info = ?, checksum = ? WHERE idx = ?",
                                       (new_json, _checksum(new_json, blobs), index))
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def load(self) -> list[StoredKeyframe]:
        """All keyframes, validated, sorted by height. Raises StoreError on any inconsistency."""
        try:
            with self._lock:
                rows = self._conn.execute("SELECT idx, info, image, px, rays, ground, desc, checksum FROM keyframes"
                                          " ORDER BY idx").fetchall()
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{self.path}: keyframe table unreadable ({e})") from None
        out = []
        for idx, info_json, image, px, rays, ground, desc, checksum in rows:
            where = f"{self.path}: keyframe {idx}"
            blobs = [bytes(image), bytes(px), bytes(rays), bytes(ground), bytes(desc)]
            if _checksum(info_json, blobs) != checksum:
                raise StoreError(f"{where}: checksum mismatch (corrupt store)")
            try:
                d = json.loads(info_json)
                info = KeyframeInfo(**{f: d[f] for f in _INFO_FIELDS}, anchor_n=d["anchor_n"],
                                    anchor_e=d["anchor_e"], chained=bool(d["chained"]))
            except (KeyError, TypeError, ValueError) as e:
                raise StoreError(f"{where}: bad metadata ({e})") from None
            vals = [getattr(info, f) for f in _INFO_FIELDS] + [info.anchor_n, info.anchor_e]
            if not all(np.isfinite(float(v)) for v in vals) or info.index != idx or info.height_m < 0:
                raise StoreError(f"{where}: non-finite or inconsistent metadata")
            img = cv2.imdecode(np.frombuffer(blobs[0], np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None or img.ndim != 2 or img.dtype != np.uint8:
                raise StoreError(f"{where}: image undecodable")
            pxa = np.frombuffer(blobs[1], np.float32)
            n = pxa.size // 2
            raysa = np.frombuffer(blobs[2], np.float32)
            grounda = np.frombuffer(blobs[3], np.float64)
            desca = np.frombuffer(blobs[4], np.uint8)
            if pxa.size != 2 * n or raysa.size != 3 * n or grounda.size != 2 * n or desca.size != 32 * n:
                raise StoreError(f"{where}: feature arrays have inconsistent sizes")
            if not (np.all(np.isfinite(pxa)) and np.all(np.isfinite(raysa)) and np.all(np.isfinite(grounda))):
                raise StoreError(f"{where}: non-finite feature coordinates")
            out.append(StoredKeyframe(info, np.asarray(img, dtype=np.uint8), pxa.reshape(n, 2).copy(), raysa.reshape(n, 3).copy(),
                                      grounda.reshape(n, 2).copy(), desca.reshape(n, 32).copy()))
        out.sort(key=lambda k: (k.info.height_m, k.info.index))
        return out
