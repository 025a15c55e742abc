"""The orthophotos shipped with orthonav, and a loader by name or path."""

from __future__ import annotations

import tomllib
from pathlib import Path

from orthonav.nav.errors import MapError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.orthomap import OrthoMap

MAPS_DIR = Path(__file__).resolve().parent


def shipped_maps() -> list[str]:
    return sorted(p.parent.name for p in MAPS_DIR.glob("*/map.toml"))


def map_meta(name: str) -> dict:
    meta_path = MAPS_DIR / name / "map.toml"
    if not meta_path.exists():
        raise MapError(f"unknown map {name!r}: expected one of {shipped_maps()} or a path to a GeoTIFF")
    with meta_path.open("rb") as f:
        return tomllib.load(f)


def load_map(name_or_path: str | Path, *, origin: LocalFrame | None = None, **overrides) -> OrthoMap:
    """Open a shipped map by name (`autzen`, `vienna`) or any georeferenced raster by path.

    Keyword overrides (terrain_height_m, dem_path, dem_offset_m) win over the map's metadata."""
    text = str(name_or_path)
    if (MAPS_DIR / text / "map.toml").exists():
        meta = map_meta(text)
        kwargs = {"terrain_height_m": meta.get("terrain_height_m", 0.0), "name": meta["name"]}
        if "dem" in meta:
            kwargs["dem_path"] = MAPS_DIR / text / meta["dem"]
            kwargs["dem_offset_m"] = meta.get("dem_offset_m", 0.0)
        kwargs.update(overrides)
        return OrthoMap(MAPS_DIR / text / meta["ortho"], origin=origin, **kwargs)
    path = Path(name_or_path)
    if not path.suffix:
        raise MapError(f"unknown map {text!r}: expected one of {shipped_maps()} or a path to a GeoTIFF")
    return OrthoMap(path, origin=origin, **overrides)


def attribution(name: str) -> str:
    return map_meta(name).get("attribution", "")
