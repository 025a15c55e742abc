"""Illustrate the cross-epoch effects on a crop of a shipped map: the crop, each stage of the
calibrated `epoch` model alone, and the whole model, side by side in one PNG for the docs.

    python -m benchmarks.illustrate_effects --out docs/images/epoch_effects.png
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from orthonav.nav.maps import load_map
from orthonav.sim.effects import EffectsConfig, epoch_effects

# The cross-epoch stages, in pipeline order, with their captions.
STAGES = (("relief", "relief lean"), ("transients", "vehicles, change"), ("phenology", "vegetation"),
          ("shadows", "another sun"), ("radiometry", "another sensor"), ("optics", "resolution, optics"))
CROP = ("vienna", 800, 1280, 320)  # map, row, column, side (px): trees, lawns, paths, buildings with shadows


def panels(image: np.ndarray, strength: float = 1.0, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """(caption, image) for the crop, each stage of epoch(strength) alone, and all of it."""
    full = epoch_effects(strength)
    out = [("map", image)]
    for name, caption in STAGES:
        alone = EffectsConfig(**{name: getattr(full, name)})
        out.append((caption, alone.apply(image, np.random.default_rng(seed))))
    rest = dataclasses.replace(EffectsConfig(), noise=full.noise, jpeg=full.jpeg)
    out.append((f"epoch:{strength:g} (all{', noise, JPEG' if rest.active else ''})", full.apply(image, np.random.default_rng(seed))))
    return out


def sheet(items: list[tuple[str, np.ndarray]], columns: int = 4) -> np.ndarray:
    """The panels on a grid with their captions above them (RGB uint8)."""
    h, w = items[0][1].shape[:2]
    bar = 26
    rows = -(-len(items) // columns)
    out = np.full((rows * (h + bar), columns * w, 3), 255, np.uint8)
    for k, (caption, img) in enumerate(items):
        r, c = divmod(k, columns)
        y, x = r * (h + bar), c * w
        out[y + bar:y + bar + h, x:x + w] = img if img.ndim == 3 else img[..., None]
        cv2.putText(out, caption, (x + 6, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images/epoch_effects.png"))
    ap.add_argument("--strength", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    name, r, c, n = CROP
    crop = np.ascontiguousarray(load_map(name).rgb[r:r + n, c:c + n])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(a.out), cv2.cvtColor(sheet(panels(crop, a.strength, a.seed)), cv2.COLOR_RGB2BGR))
    print(f"wrote {a.out}")
    return a.out


if __name__ == "__main__":
    main()
