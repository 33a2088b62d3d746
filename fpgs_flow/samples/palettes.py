"""Palettes and lighting of the synthetic worlds.

``day`` is the capture palette; the others are the style targets. A palette
swap changes albedos, sky and light colours but not the geometry or the sun
direction, so a test view rendered with another palette is the ground truth
of a perfect photorealistic stylisation of that view.
"""

from __future__ import annotations

from dataclasses import dataclass

from fpgs_flow.errors import UserInputError

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Palette:
    name: str
    road: RGB
    marking: RGB
    sidewalk: RGB
    terrain: RGB
    walls: tuple[RGB, ...]
    roof: RGB
    window: RGB
    window_lit: RGB
    lit_window_fraction: float
    cars: tuple[RGB, ...]
    glass: RGB
    trunk: RGB
    canopy: RGB
    pole: RGB
    sky_horizon: RGB
    sky_zenith: RGB
    sun_color: RGB
    ambient: RGB
    sun_glow: float = 0.0


DAY = Palette(
    name="day",
    road=(0.36, 0.36, 0.38),
    marking=(0.92, 0.92, 0.88),
    sidewalk=(0.62, 0.60, 0.56),
    terrain=(0.34, 0.46, 0.22),
    walls=((0.78, 0.70, 0.58), (0.66, 0.44, 0.36), (0.74, 0.74, 0.72), (0.56, 0.60, 0.66), (0.82, 0.78, 0.62)),
    roof=(0.40, 0.36, 0.34),
    window=(0.22, 0.30, 0.40),
    window_lit=(0.0, 0.0, 0.0),
    lit_window_fraction=0.0,
    cars=((0.70, 0.10, 0.10), (0.12, 0.22, 0.55), (0.85, 0.85, 0.85), (0.15, 0.15, 0.16), (0.80, 0.62, 0.12)),
    glass=(0.10, 0.12, 0.15),
    trunk=(0.35, 0.25, 0.16),
    canopy=(0.22, 0.42, 0.16),
    pole=(0.45, 0.45, 0.47),
    sky_horizon=(0.78, 0.86, 0.95),
    sky_zenith=(0.40, 0.60, 0.88),
    sun_color=(0.62, 0.60, 0.55),
    ambient=(0.50, 0.52, 0.58),
)

SUNSET = Palette(
    name="sunset",
    road=(0.40, 0.34, 0.34),
    marking=(0.95, 0.85, 0.70),
    sidewalk=(0.70, 0.58, 0.50),
    terrain=(0.42, 0.40, 0.18),
    walls=((0.90, 0.66, 0.46), (0.78, 0.42, 0.32), (0.86, 0.72, 0.62), (0.68, 0.56, 0.60), (0.92, 0.74, 0.50)),
    roof=(0.46, 0.32, 0.30),
    window=(0.55, 0.36, 0.28),
    window_lit=(0.0, 0.0, 0.0),
    lit_window_fraction=0.0,
    cars=((0.78, 0.18, 0.12), (0.30, 0.24, 0.50), (0.92, 0.80, 0.70), (0.20, 0.14, 0.14), (0.90, 0.56, 0.14)),
    glass=(0.30, 0.18, 0.16),
    trunk=(0.36, 0.20, 0.12),
    canopy=(0.36, 0.34, 0.12),
    pole=(0.52, 0.42, 0.40),
    sky_horizon=(0.98, 0.62, 0.36),
    sky_zenith=(0.46, 0.36, 0.60),
    sun_color=(0.80, 0.50, 0.28),
    ambient=(0.48, 0.36, 0.38),
    sun_glow=0.6,
)

WINTER = Palette(
    name="winter",
    road=(0.46, 0.47, 0.50),
    marking=(0.86, 0.88, 0.90),
    sidewalk=(0.86, 0.88, 0.92),
    terrain=(0.90, 0.92, 0.95),
    walls=((0.72, 0.70, 0.68), (0.60, 0.46, 0.42), (0.78, 0.80, 0.82), (0.52, 0.58, 0.66), (0.74, 0.72, 0.66)),
    roof=(0.92, 0.93, 0.96),
    window=(0.30, 0.36, 0.44),
    window_lit=(0.0, 0.0, 0.0),
    lit_window_fraction=0.0,
    cars=((0.62, 0.16, 0.16), (0.18, 0.26, 0.48), (0.86, 0.86, 0.88), (0.18, 0.18, 0.20), (0.70, 0.58, 0.22)),
    glass=(0.16, 0.18, 0.22),
    trunk=(0.28, 0.22, 0.18),
    canopy=(0.78, 0.82, 0.84),
    pole=(0.50, 0.50, 0.54),
    sky_horizon=(0.82, 0.84, 0.88),
    sky_zenith=(0.62, 0.66, 0.74),
    sun_color=(0.30, 0.31, 0.34),
    ambient=(0.66, 0.68, 0.74),
)

NIGHT = Palette(
    name="night",
    road=(0.20, 0.20, 0.24),
    marking=(0.60, 0.60, 0.56),
    sidewalk=(0.32, 0.30, 0.32),
    terrain=(0.14, 0.20, 0.14),
    walls=((0.50, 0.46, 0.44), (0.44, 0.32, 0.30), (0.48, 0.48, 0.52), (0.36, 0.40, 0.48), (0.52, 0.50, 0.42)),
    roof=(0.22, 0.22, 0.26),
    window=(0.08, 0.10, 0.16),
    window_lit=(0.95, 0.78, 0.42),
    lit_window_fraction=0.45,
    cars=((0.50, 0.08, 0.10), (0.10, 0.16, 0.40), (0.60, 0.62, 0.66), (0.10, 0.10, 0.12), (0.56, 0.44, 0.10)),
    glass=(0.05, 0.06, 0.09),
    trunk=(0.18, 0.14, 0.12),
    canopy=(0.10, 0.20, 0.12),
    pole=(0.30, 0.30, 0.34),
    sky_horizon=(0.10, 0.12, 0.24),
    sky_zenith=(0.02, 0.03, 0.09),
    sun_color=(0.16, 0.18, 0.26),
    ambient=(0.20, 0.22, 0.32),
)

PALETTES: dict[str, Palette] = {p.name: p for p in (DAY, SUNSET, WINTER, NIGHT)}
STYLE_NAMES: tuple[str, ...] = ("sunset", "winter", "night")


def get_palette(name: str) -> Palette:
    try:
        return PALETTES[name]
    except KeyError:
        raise UserInputError(f"unknown palette {name!r}; known: {', '.join(PALETTES)}") from None
