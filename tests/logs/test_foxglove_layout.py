"""The shipped Foxglove layout is well formed and shows only topics a run records."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader
from typer.testing import CliRunner

from orthonav import matcher as matcher_registry
from orthonav.logs import schemas as s
from orthonav.scenarios.cli import app
from orthonav.scenarios.runner import run
from tests.scenarios.small_scenarios import make_scenario

LAYOUT = Path(__file__).resolve().parents[2] / "logs" / "foxglove_layout.json"


def _panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def _topics(config: dict) -> set[str]:
    found = set(config.get("topicColors", {})) | set(config.get("topics", {}))
    found |= {p["value"].split(".", 1)[0] for p in config.get("paths", [])}
    for key in ("followTopic",):
        if config.get(key):
            found.add(config[key])
    if "imageMode" in config:
        found.add(config["imageMode"]["imageTopic"])
    return found


def test_the_layout_tree_and_its_panels_agree():
    layout = json.loads(LAYOUT.read_text())
    assert sorted(_panels(layout["layout"])) == sorted(layout["configById"])
    kinds = {p.split("!")[0] for p in layout["configById"]}
    assert kinds == {"map", "Plot", "Image", "3D"}


def test_every_topic_of_the_layout_is_recorded(tmp_path):
    run(make_scenario("duration_s=20", "fix_source.kind=\"matcher\"", "matcher.name=\"sift\"", "record.camera_every_n=1"), tmp_path)
    with open(tmp_path / "flight.mcap", "rb") as f:
        recorded = {channel.topic for _, channel, _ in make_reader(f).iter_messages()}
    layout = json.loads(LAYOUT.read_text())
    wanted = set().union(*(_topics(c) for c in layout["configById"].values()))
    fix_topics = {s.fix_topic(f"matcher:{n}") for n in matcher_registry.available()} | {s.fix_topic("oracle")}
    assert wanted - fix_topics <= recorded, wanted - recorded  # one fix topic per run: its fix source's
    assert fix_topics <= wanted and {s.TOPIC_TF, s.TOPIC_ERROR, s.fix_topic("matcher:sift")} <= recorded


def test_export_writes_the_layout(tmp_path):
    res = CliRunner().invoke(app, ["export", "foxglove-layout", "--out", str(tmp_path / "l.json")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "l.json").read_text()) == json.loads(LAYOUT.read_text())
