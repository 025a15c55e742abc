"""The generated documentation is what `python -m benchmarks.make_docs` makes of the committed
sources (results JSON, scenario schema, weights sidecar): a stale page fails here, and a results
file without a field a page needs is an error that names the file and the field."""

from __future__ import annotations

import json
import re

import pytest

from benchmarks import make_docs

ROOT = make_docs.ROOT
PAGES = {"docs/benchmarks/index.md", "docs/benchmarks/sim.md", "docs/benchmarks/fusion.md", "docs/benchmarks/closed_loop.md",
         "docs/benchmarks/matcher.md", "docs/benchmarks/eval_matcher.md", "docs/benchmarks/avl.md",
         "docs/benchmarks/effects_ablation.md", "docs/benchmarks/rotation.md", "docs/benchmarks/appearance.md", "docs/benchmarks/log_replay.md",
         "docs/benchmarks/autopilot.md",
         "docs/scenarios.md", "docs/training.md"}


@pytest.fixture(scope="module")
def generated():
    return make_docs.outputs(ROOT)


def test_generated_docs_are_current(generated):
    stale = make_docs.stale(ROOT, generated)
    assert not stale, "stale (regenerate with `python -m benchmarks.make_docs`): " + ", ".join(map(str, stale))


def test_every_page_is_generated(generated):
    assert {p.as_posix() for p in generated} == PAGES | {"README.md"}


def test_readme_figures_block_is_the_headline(generated):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert make_docs.BEGIN in text and make_docs.END in text, "README lost its figures markers"
    block = text.split(make_docs.BEGIN, 1)[1].split(make_docs.END, 1)[0]
    assert block == "\n" + make_docs.readme_block(make_docs.Results(ROOT / make_docs.RESULTS))
    assert generated[make_docs.Path("README.md")] == text


def test_output_is_deterministic(generated):
    assert make_docs.outputs(ROOT) == generated


def test_pages_speak_of_what_was_measured(generated):
    for path, text in generated.items():
        assert not re.search(r"\bsessions?\b", text, re.I), path


def test_a_missing_field_names_the_file_and_the_field(tmp_path):
    data = json.loads((ROOT / make_docs.RESULTS / "bench_sim.json").read_text(encoding="utf-8"))
    del data["flights"][0]["realtime_factor"]
    (tmp_path / "bench_sim.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(make_docs.ResultsError, match=r"bench_sim\.json: field 'flights\[0\]\.realtime_factor': missing"):
        make_docs.sim_page(make_docs.Results(tmp_path))


def test_a_missing_results_file_is_named(tmp_path):
    with pytest.raises(make_docs.ResultsError, match=r"bench_fusion\.json: missing results file"):
        make_docs.fusion_page(make_docs.Results(tmp_path))


def test_a_mistyped_field_is_named(tmp_path):
    data = json.loads((ROOT / make_docs.RESULTS / "bench_fusion.json").read_text(encoding="utf-8"))
    data["results"]["fixed_lag"]["rows"][1]["update_ms_median"] = "fast"
    (tmp_path / "bench_fusion.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(make_docs.ResultsError, match=r"field 'results\.fixed_lag\.rows\[1\]\.update_ms_median': expected a number"):
        make_docs.fusion_page(make_docs.Results(tmp_path))


def test_the_block_between_the_markers_is_replaced_and_nothing_else():
    text = f"head\n{make_docs.BEGIN}\nold\n{make_docs.END}\ntail\n"
    assert make_docs.replace_block(text, "new\n") == f"head\n{make_docs.BEGIN}\nnew\n{make_docs.END}\ntail\n"
    assert make_docs.replace_block("no markers\n", "new\n") is None
    assert make_docs.replace_block(f"{make_docs.END}\n{make_docs.BEGIN}\n", "new\n") is None
