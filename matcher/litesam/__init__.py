"""LiteSAM (Remote Sensing 2025): a 6.31 M-parameter semi-dense matcher for satellite/aerial
images, written from shared/reference/litesam.md (EfficientLoFTR lineage).

    from orthonav.matcher.litesam import LiteSAMMatcher, build_litesam
    m = LiteSAMMatcher(mode="opt", precision="bf16", num_threads=2)   # shipped weights
    matches = m.match(frame_gray, crop_gray)

Modules: backbone (MobileOne-S3, reparameterizable), taiformer (attention), coarse (coarse
matching), fine (FPN, pixel-level and MinGRU refinement), geometry (pixel conventions),
model (the network and its config), weights (safetensors I/O), inference (the Matcher).
"""

from orthonav.matcher.litesam.geometry import cell_centers, point_to_cell, point_to_window_pixel, window_offsets
from orthonav.matcher.litesam.inference import DEFAULT_WEIGHTS, LiteSAMMatcher, build_litesam
from orthonav.matcher.litesam.model import DEFAULT_CONFIG, LiteSAM, LiteSAMConfig, count_parameters
from orthonav.matcher.litesam.weights import load_weights, read_config, save_weights

__all__ = [
    "DEFAULT_CONFIG", "DEFAULT_WEIGHTS", "LiteSAM", "LiteSAMConfig", "LiteSAMMatcher", "build_litesam",
    "cell_centers", "count_parameters", "load_weights", "point_to_cell", "point_to_window_pixel",
    "read_config", "save_weights", "window_offsets",
]
