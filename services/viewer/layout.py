"""The Foxglove layout of the view, built with foxglove-sdk's own layout types (foxglove.layouts).

It opens on a 3D panel, seen from above in the map frame, with every topic of
:func:`services.viewer.core.all_topics` switched on (map, scans, poses, the tf tree, plans, the
waypoint being driven to, goals, tracked movers with their predicted paths), beside a Raw Messages
panel of each robot's NavStatus and a transform tree. ``layout.json`` beside this file is
``layout_json(("r0",))`` (a test keeps them equal); ``agv view --layout-out FILE --robots r0,r1``
writes one for other robots. In Foxglove: Layouts -> Import from file.
"""

from __future__ import annotations

import json
import os

import foxglove.layouts as fl

from services.viewer import core

SHIPPED = os.path.join(os.path.dirname(__file__), "layout.json")
DEFAULT_ROBOTS = ("r0",)


def _topic_settings(robot: str) -> dict[str, fl.BaseRendererTopicSettings]:
    t = lambda leaf: core.robot_topic(robot, leaf)  # noqa: E731
    return {
        t("scan"): fl.BaseRendererLaserScanTopicSettings(visible=True, point_size=4.0, color_mode="flat",
                                                         flat_color="#ff3030"),
        t("odom"): fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#2080ff"),
        t("plan"): fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.04),
        t("waypoint"): fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        t("goal"): fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#ff2060"),
        t("movers"): fl.BaseRendererSceneUpdateTopicSettings(visible=True),
    }


def build(robots: tuple[str, ...] | list[str] = DEFAULT_ROBOTS) -> fl.Layout:
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        core.MAP_TOPIC: fl.BaseRendererGridTopicSettings(visible=True, color_mode="gradient", color_field="occupancy",
                                                         gradient=("#ffffffff", "#202020ff"), min_value=0.0,
                                                         max_value=100.0, draw_behind=True, frame_locked=False),
    }
    for r in robots:
        topics.update(_topic_settings(r))
    three_d = fl.ThreeDeePanel(title="AGV Nav", config=fl.ThreeDeeConfig(
        follow_tf=core.WORLD_FRAME, fixed_frame=core.WORLD_FRAME, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=14.0, phi=0.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0)),
        transforms={core.frame(r, f): fl.BaseRendererLayerSettingsTransform(visible=True)
                    for r in robots for f in ("odom", "base_link")},
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=False)},
        topics=topics,
    ))
    side = fl.StackContainer(panels=[
        *(fl.StackItem(size=1.0, panel=fl.RawMessagesPanel(
            title=f"{r} NavStatus", config=fl.RawMessagesConfig(topic_path=core.robot_topic(r, "nav_status"))))
          for r in robots),
        fl.StackItem(size=1.0, panel=fl.TransformTreePanel()),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=1, content=side)]))


def layout_json(robots: tuple[str, ...] | list[str] = DEFAULT_ROBOTS) -> str:
    """The layout as a file's text (indented, one trailing newline)."""
    return json.dumps(json.loads(build(robots).to_json()), indent=2) + "\n"


def topics_of(layout: dict) -> set[str]:
    """Every topic a layout's panels name (its 3D panel's topics and Raw Messages' topic paths)."""
    found: set[str] = set()

    def walk(v):
        if isinstance(v, dict):
            if isinstance(v.get("topics"), dict):
                found.update(v["topics"])
            if isinstance(v.get("topicPath"), str):
                found.add(v["topicPath"])
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)

    walk(layout)
    return found
