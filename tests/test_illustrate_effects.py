"""benchmarks.illustrate_effects writes the docs' sheet of the cross-epoch effects."""

from __future__ import annotations

import cv2

from benchmarks import illustrate_effects as ill


def test_the_sheet_holds_the_map_each_stage_and_the_whole_model(tmp_path):
    out = ill.main(["--out", str(tmp_path / "sheet.png"), "--strength", "0.5"])
    img = cv2.imread(str(out))
    side = ill.CROP[3]
    assert img.shape == (2 * (side + 26), 4 * side, 3)  # 8 panels: the map, six stages, all of them
    again = ill.panels(cv2.cvtColor(img[26:26 + side, :side], cv2.COLOR_BGR2RGB), 0.5)
    assert [c for c, _ in again][:2] == ["map", "relief lean"] and len(again) == 2 + len(ill.STAGES)
