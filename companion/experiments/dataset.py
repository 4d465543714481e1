"""The experiments' ground photographs: their registry (source, licence, GSD, sha256), the user cache they
are fetched into, and the fetch itself (`companion data fetch`).

A fresh install has none of the photographs; `fetch()` downloads each one from its public source with
pooch (or copies it from a local mirror folder for machines without a network), checks it against the
sha256 shipped in `companion/assets/data_registry.toml`, and writes the sources and licences beside
them, so a user can reproduce the experiments on the same pixels the committed tables were flown on.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import DataMissing
from companion.sim.worldspec import ASSETS

REGISTRY = ASSETS / "data_registry.toml"
LICENCE_TEXTS = ASSETS / "licenses"
#: environment variable naming the cache folder (default: the user cache, e.g. ~/.cache/companion/data)
CACHE_ENV = "COMPANION_DATA"


@dataclass(frozen=True)
class DataFile:
    """One photograph of the registry."""

    name: str
    sha256: str
    url: str
    licence: str
    source: str
    gsd_m_per_px: float | None = None
    notes: str = ""
    derived: str = ""  # how the file is made from its download ("drop_alpha"), "" when it is the download
    pixels_sha256: str = ""  # checksum of the decoded pixels of a derived file


def registry() -> list[DataFile]:
    """Every file of the registry shipped with the package."""
    with REGISTRY.open("rb") as fh:
        data: dict[str, Any] = tomllib.load(fh)
    return [DataFile(**entry) for entry in data["file"]]


def cache_dir() -> Path:
    """Where fetched photographs live: $COMPANION_DATA, else the user cache (pooch.os_cache)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    import pooch

    return Path(pooch.os_cache("companion")) / "data"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pixels_sha256(path: Path) -> str:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataMissing(f"{path.name}: not an image")
    return hashlib.sha256(img.tobytes()).hexdigest()


def is_fetched(folder: Path, files: list[DataFile] | None = None) -> bool:
    """True when `folder` holds every registry file (by name and size of a completed fetch; checksums are
    checked when fetched)."""
    return folder.is_dir() and all((folder / f.name).is_file() for f in files or registry())


def _drop_alpha(download: Path, target: Path) -> None:
    import cv2

    img = cv2.imread(str(download), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataMissing(f"{target.name}: the download is not an image")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if not cv2.imwrite(str(target), img):
        raise OSError(f"could not write {target}")


DERIVATIONS: dict[str, Callable[[Path, Path], None]] = {"drop_alpha": _drop_alpha}


def _mismatch(f: DataFile, where: str, got: str) -> DataMissing:
    return DataMissing(f"{f.name} from {where}: sha256 {got} does not match the registry's {f.sha256} "
                       f"(a corrupt or different file; delete it and fetch again)")


def _from_mirror(f: DataFile, mirror: Path, target: Path) -> None:
    src = mirror / f.name
    if not src.is_file():
        raise DataMissing(f"{f.name} is missing from the mirror {mirror} (expected sha256 {f.sha256})")
    got = sha256(src)
    if got != f.sha256:
        raise _mismatch(f, f"the mirror {mirror}", got)
    tmp = target.with_suffix(target.suffix + ".part")
    shutil.copyfile(src, tmp)
    tmp.replace(target)


def _from_network(f: DataFile, target: Path) -> None:
    import pooch

    if not f.derived:
        pooch.retrieve(f.url, known_hash=f"sha256:{f.sha256}", fname=f.name, path=target.parent, progressbar=False)
        return
    raw = Path(pooch.retrieve(f.url, known_hash=None, fname=f.name + ".download", path=target.parent,
                              progressbar=False))
    tmp = target.with_name(target.stem + ".part" + target.suffix)  # keeps the image extension for imwrite
    DERIVATIONS[f.derived](raw, tmp)
    got = _pixels_sha256(tmp)
    if got != f.pixels_sha256:
        tmp.unlink(missing_ok=True)
        raise DataMissing(f"{f.name} made from {f.url}: pixel sha256 {got} does not match the registry's "
                          f"{f.pixels_sha256} (the source changed)")
    tmp.replace(target)
    raw.unlink(missing_ok=True)


def fetch(mirror: Path | None = None, dest: Path | None = None,
          progress: Callable[[str], None] | None = None) -> Path:
    """Bring every registry file into `dest` (default: the cache), from `mirror` when given (a folder laid
    out like the data set: the files by name) else from its source URL; files already there with the
    right checksum are kept. Writes SOURCES.md and the licence texts beside them. DataMissing names the
    first file that is missing or whose checksum differs."""
    dest = dest or cache_dir()
    dest.mkdir(parents=True, exist_ok=True)
    files = registry()
    for i, f in enumerate(files, 1):
        target = dest / f.name
        have = target.is_file() and (sha256(target) == f.sha256 or
                                     (bool(f.derived) and _pixels_sha256(target) == f.pixels_sha256))
        if not have:
            if mirror is not None:
                _from_mirror(f, mirror, target)
            else:
                _from_network(f, target)
        if progress is not None:
            progress(f"[{i}/{len(files)}] {f.name}: {'kept' if have else 'fetched'} ({f.licence})")
    write_sources(dest, files)
    return dest


def write_sources(dest: Path, files: list[DataFile] | None = None) -> Path:
    """SOURCES.md (file, licence, source, GSD) and the licence texts into `dest`."""
    rows = ["# Ground photographs of the companion experiments", "",
            "Fetched by `companion data fetch`; each file's checksum is in the package's data_registry.toml.",
            "CC0 files need no attribution; CC BY 3.0: \"Gazebo model database (osrf/gazebo_models), CC BY 3.0\" "
            "with the model author; BSD: the notices in LICENSES/.", "",
            "| file | licence | source | GSD m/px | notes |", "|---|---|---|---|---|"]
    for f in files or registry():
        rows.append(f"| `{f.name}` | {f.licence} | {f.source} | {f.gsd_m_per_px or '–'} | {f.notes} |")
    path = dest / "SOURCES.md"
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    (dest / "LICENSES").mkdir(exist_ok=True)
    for text in LICENCE_TEXTS.glob("*.txt"):
        shutil.copyfile(text, dest / "LICENSES" / text.name)
    return path
