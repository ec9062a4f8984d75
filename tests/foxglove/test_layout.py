"""The Foxglove layout in the repository (docs/services/foxglove-layout.json) shows what the
bridge and the recordings carry: every panel of its tree is configured, every message path
names a topic the bridge advertises (a key of the topic list, or a scene channel) and a field
that topic's schema has, and the 3D panel renders the world frame following the box, with the
scene on."""

from __future__ import annotations

import json
import re
from pathlib import Path

from schemas import key_matches, load_schema, topics
from services import scene
from services.foxglove.bridge import bridged_topics

LAYOUT = Path(__file__).parents[2] / "docs" / "services" / "foxglove-layout.json"
PATH = re.compile(r"^(?P<topic>[A-Za-z0-9_/]+?)(?P<fields>(\.[a-z_]+(\[\d+\])?)*)$")


def panels(node) -> list[str]:
    return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])


def schema_of(topic: str) -> dict:
    rel = topic.removeprefix("lab/")
    matches = [t for t in bridged_topics(topics()) if key_matches(t.key, rel)]
    assert matches, f"{topic}: no key of the topic list"
    return load_schema(min(matches, key=lambda t: t.key.count("*")).schema)


def check_path(value: str) -> None:
    m = PATH.match(value)
    assert m, value
    props = schema_of(m["topic"])["properties"]
    for field in filter(None, m["fields"].split(".")):
        name, _, index = field.partition("[")
        assert name in props, (value, name)
        kind = props[name]["type"]
        assert ("array" in kind) == bool(index), (value, kind)


def test_the_layout_shows_what_the_lab_publishes():
    layout = json.loads(LAYOUT.read_text())
    ids = panels(layout["layout"])
    assert sorted(ids) == sorted(layout["configById"])
    kinds = {i.split("!")[0] for i in ids}
    assert {"3D", "Plot", "StateTransitions", "RawMessages", "RosOut"} <= kinds
    values = []
    for panel_id, config in layout["configById"].items():
        values += [s["value"] for s in config.get("paths", [])]
        if panel_id.startswith("RawMessages"):
            values.append(config["topicPath"])
    for value in values:
        check_path(value)
    plotted = set(values)
    assert {"lab/control/status.crosstrack_m", "lab/control/status.force_desired_n[0]", "lab/force/robot2.force_n",
            "lab/cmd/robot1.v_m_s", "lab/cmd/robot2.omega_rad_s", "lab/control/status.mode"} <= plotted
    three_d = next(c for i, c in layout["configById"].items() if i.startswith("3D"))
    assert (three_d["fixedFrame"], three_d["followTf"]) == (scene.WORLD_FRAME, "box")
    assert three_d["topics"] == {scene.SCENE_TOPIC: {"visible": True}}
    log = next(c for i, c in layout["configById"].items() if i.startswith("RosOut"))
    assert log["topicToRender"] == scene.LOG_TOPIC
