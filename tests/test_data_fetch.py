"""`companion data fetch`: the registry against the data set, a fetch from a mirror folder that the
experiments then find in the cache, and the clear errors of a corrupt or incomplete mirror. No test here
reaches the network: ../shared/data is the mirror (the tests skip, saying so, without it)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.cli import main
from companion.errors import DataMissing
from companion.experiments import data, dataset, environments

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_mirror = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data (the mirror of these tests) not present")


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty user cache, and no ../shared/data fallback: only what is fetched is found."""
    c = tmp_path / "cache"
    monkeypatch.setenv(dataset.CACHE_ENV, str(c))
    monkeypatch.setattr(data, "DEFAULT_DATA", tmp_path / "no-shared-data")
    return c


def mirror_copy(tmp_path: Path) -> Path:
    """A mirror of links to ../shared/data's files (cheap to alter one of them)."""
    m = tmp_path / "mirror"
    m.mkdir()
    for f in dataset.registry():
        (m / f.name).symlink_to(SHARED / f.name)
    return m


@needs_mirror
def test_the_registry_lists_every_photograph_of_the_data_set_with_its_checksum() -> None:
    files = dataset.registry()
    images = {p.name for p in SHARED.iterdir() if p.suffix.lower() in (".png", ".jpg")}
    assert {f.name for f in files} == images
    for f in files:
        assert dataset.sha256(SHARED / f.name) == f.sha256, f.name
        assert f.url.startswith("https://") and f.licence and f.source
    assert all(f.gsd_m_per_px for f in files)
    assert {e.texture for e in data.ENVIRONMENTS} <= {f.name for f in files}


def test_without_data_the_experiments_say_how_to_get_it(cache: Path, tmp_path: Path) -> None:
    with pytest.raises(DataMissing, match="companion data fetch"):
        data.data_dir()
    with pytest.raises(DataMissing, match="--data"):
        data.data_dir(tmp_path / "missing")


@needs_mirror
def test_after_a_mirror_fetch_the_experiments_find_their_data_in_the_cache(
        cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "fetch", "--mirror", str(SHARED)]) == 0
    assert "29 files in" in capsys.readouterr().out
    assert data.data_dir() == cache
    specs = environments.plan(1, cache / "out", None)
    for s in specs:
        surface = Path(s.scenario.surface or "")
        assert surface.parent == cache and dataset.sha256(surface) == dataset.sha256(SHARED / surface.name)
    sources = (cache / "SOURCES.md").read_text()
    assert "CC BY 3.0" in sources and "osrf/gazebo_models" in sources
    assert (cache / "LICENSES" / "BSD-2-Clause_drone_dataset_brighton_beach.txt").is_file()
    # a second fetch keeps what is there
    assert main(["data", "fetch", "--mirror", str(SHARED)]) == 0
    assert "fetched" not in capsys.readouterr().err


@needs_mirror
def test_a_corrupt_file_in_the_mirror_is_refused_naming_it_and_its_checksum(cache: Path, tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    m = mirror_copy(tmp_path)
    bad = next(f for f in dataset.registry() if f.name == data.ENVIRONMENTS[0].texture)
    (m / bad.name).unlink()
    (m / bad.name).write_bytes((SHARED / bad.name).read_bytes()[:-100])  # cut short, as by a failed copy
    assert main(["data", "fetch", "--mirror", str(m)]) == 1
    err = capsys.readouterr().err
    assert bad.name in err and bad.sha256 in err and "does not match" in err
    assert not (cache / bad.name).exists()
    (m / bad.name).unlink()
    with pytest.raises(DataMissing, match=f"{bad.name} is missing from the mirror .*{bad.sha256}"):
        dataset.fetch(m)


def test_a_derived_file_is_made_from_its_download_and_checked_by_its_pixels(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The network path of a file the data set changed (an alpha channel dropped), with the download
    stood in for by a local RGBA image."""
    import pooch

    rgb = np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    rgba = np.dstack([rgb, np.full((8, 8), 7, np.uint8)])

    def retrieve(url: str, known_hash: Any, fname: str, path: Path, progressbar: bool) -> str:
        assert known_hash is None and url == "https://example.org/a.png"
        out = Path(path) / fname
        cv2.imwrite(str(out.with_suffix(".png")), rgba)
        out.with_suffix(".png").rename(out)
        return str(out)

    monkeypatch.setattr(pooch, "retrieve", retrieve)
    f = dataset.DataFile("a.png", "0" * 64, "https://example.org/a.png", "CC0", "x", derived="drop_alpha",
                         pixels_sha256=hashlib.sha256(rgb.tobytes()).hexdigest())
    dataset._from_network(f, tmp_path / "a.png")
    assert np.array_equal(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED), rgb)
    assert not (tmp_path / "a.png.download").exists()
    wrong = dataset.DataFile(**{**f.__dict__, "pixels_sha256": "1" * 64})
    with pytest.raises(DataMissing, match="pixel sha256"):
        dataset._from_network(wrong, tmp_path / "b.png")


def test_data_list_prints_sources_and_licences(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "list"]) == 0
    out = capsys.readouterr().out
    assert "grass_lawn_gazebo-cloverleaf_1024.png\tCC BY 3.0\tosrf/gazebo_models@" in out
