"""The ground photographs of the development data set (../shared/data, SOURCES.md) with their ground
sample distance (midpoint of the estimate in SOURCES.md), for benchmarks and experiments. Users' worlds
come from world files or `--ground IMAGE --gsd M` instead."""

from __future__ import annotations

from pathlib import Path

#: file name -> estimated ground sample distance (m/px)
SURFACE_GSD: dict[str, float] = {
    "asphalt_closeup-aggregate_gazebo-tarmac_1024.png": 0.0005,
    "asphalt_cracked_polyhaven-asphalt_02_2k.jpg": 0.00125,
    "asphalt_smooth-lowtexture_polyhaven-asphalt_06_1k.jpg": 0.0015,
    "asphalt_weathered_polyhaven-aerial_asphalt_01_1k.jpg": 0.004,
    "concrete_brushed_polyhaven-brushed_concrete_1k.jpg": 0.0015,
    "concrete_pavement-lowtexture_gazebo-cloverleaf_1024.png": 0.003,
    "grass_closeup_skimage_512_gray.png": 0.00075,
    "grass_dry-patchy_gazebo-vrc_driving_terrain_512.png": 0.005,
    "grass_lawn_gazebo-cloverleaf_1024.png": 0.00225,
    "grass_moss-leaves_ambientcg-Ground037_1024.png": 0.0025,
    "grass_moss-pebbles_polyhaven-aerial_grass_rock_1k.jpg": 0.0045,
    "grass_sand-stones_polyhaven-coast_sand_rocks_02_1k.jpg": 0.004,
    "gravel_closeup_skimage_512_gray.png": 0.001,
    "gravel_dirt-trail_polyhaven-rocky_trail_1k.jpg": 0.00125,
    "gravel_stones-on-grass_polyhaven-aerial_rocks_01_1k.jpg": 0.004,
    "paving_brick-herringbone_polyhaven-brick_floor_1k.jpg": 0.001,
    "paving_concrete-pavers_polyhaven-blue_floor_tiles_01_1k.jpg": 0.0013,
    "paving_dark-tiles_polyhaven-brick_villa_floor_1k.jpg": 0.00175,
    "paving_flagstones-in-grass_polyhaven-rocky_terrain_1k.jpg": 0.0025,
    "paving_granite-setts-fan_polyhaven-floor_pattern_02_2k.jpg": 0.0011,
    "paving_square-tiles_polyhaven-brown_floor_tiles_1k.jpg": 0.002,
    "soil_dirt-twigs_polyhaven-aerial_ground_rock_1k.jpg": 0.004,
    "soil_dry-cracked-mud_px4-mount_1024.png": 0.00125,
    "soil_mud-leaves_gazebo-mud_box_512.png": 0.00175,
    "soil_mud-pebbles_polyhaven-brown_mud_rocks_01_1k.jpg": 0.001,
}

#: the surfaces SOURCES.md calls hard cases (almost featureless)
LOW_TEXTURE = ("asphalt_smooth-lowtexture_polyhaven-asphalt_06_1k.jpg",
               "concrete_pavement-lowtexture_gazebo-cloverleaf_1024.png")


def shared_data_dir() -> Path | None:
    """The development data folder beside the checkout, if present."""
    d = Path(__file__).resolve().parents[2].parent / "shared" / "data"
    return d if d.is_dir() else None


def shared_surfaces(include_low_texture: bool = True) -> list[tuple[Path, float]]:
    """(path, gsd) of every surface texture present in ../shared/data."""
    d = shared_data_dir()
    if d is None:
        return []
    return [(d / name, gsd) for name, gsd in sorted(SURFACE_GSD.items())
            if (d / name).is_file() and (include_low_texture or name not in LOW_TEXTURE)]
