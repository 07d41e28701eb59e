"""Foxglove / RViz markers of one world-state frame (visualization_msgs/MarkerArray).

Robots are coloured cylinders with a heading arrow and a line to the target they go for,
moving obstacles grey cylinders, static ones dark, targets flat discs (filled with the robot's
colour once claimed), communication links thin lines between robots in range.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from sim_node.config import ScenarioConfig

_PALETTE = np.array([
    [0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
    [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5],
    [0.74, 0.74, 0.13], [0.09, 0.75, 0.81],
])


def robot_color(i: int, alpha: float = 1.0) -> ColorRGBA:
    r, g, b = _PALETTE[i % len(_PALETTE)]
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=alpha)


def _marker(ns: str, ident: int, kind: int, stamp_ns: int, color: ColorRGBA) -> Marker:
    m = Marker()
    m.header.frame_id = "world"
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.ns, m.id, m.type, m.action = ns, ident, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = color
    m.lifetime = Duration(sec=1)
    return m


def _point(xy, z: float = 0.0) -> Point:
    return Point(x=float(xy[0]), y=float(xy[1]), z=z)


def world_markers(frame: dict, config: ScenarioConfig, stamp_ns: int) -> MarkerArray:
    markers: list[Marker] = []
    pos, theta = frame["robot_pos"], frame["robot_theta"]
    present = frame["robot_active"] | frame["robot_arrived"]
    for i, (xy, th) in enumerate(zip(pos, theta, strict=True)):
        body = _marker("robots", i, Marker.CYLINDER, stamp_ns, robot_color(i))
        body.pose.position = _point(xy, 0.05)
        d = 2 * float(frame["robot_radius"][i])
        body.scale.x = body.scale.y = d
        body.scale.z = 0.1
        markers.append(body)
        arrow = _marker("headings", i, Marker.ARROW, stamp_ns, robot_color(i))
        tip = xy + 2.0 * float(frame["robot_radius"][i]) * np.array([np.cos(th), np.sin(th)])
        arrow.points = [_point(xy, 0.11), _point(tip, 0.11)]
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.02, 0.04, 0.04
        markers.append(arrow)
        goal = int(frame["robot_claim"][i]) if frame["robot_claim"][i] >= 0 else int(
            frame["selected_target"][i])
        line = _marker("chosen_targets", i, Marker.LINE_LIST, stamp_ns, robot_color(i, 0.6))
        line.points = [_point(xy, 0.01), _point(frame["targets"][goal], 0.01)]
        line.scale.x = 0.01
        markers.append(line)
    n_moving = int(frame["num_moving_obstacles"])
    for k, (xy, r) in enumerate(zip(frame["obstacle_pos"], frame["obstacle_radius"],
                                    strict=True)):
        shade = 0.45 if k < n_moving else 0.2
        ob = _marker("obstacles", k, Marker.CYLINDER, stamp_ns,
                     ColorRGBA(r=shade, g=shade, b=shade, a=1.0))
        ob.pose.position = _point(xy, 0.05)
        ob.scale.x = ob.scale.y = 2 * float(r)
        ob.scale.z = 0.1
        markers.append(ob)
    for t, xy in enumerate(frame["targets"]):
        owner = int(frame["target_claimed_by"][t])
        color = robot_color(owner) if owner >= 0 else ColorRGBA(r=1.0, g=0.84, b=0.0, a=0.8)
        disc = _marker("targets", t, Marker.CYLINDER, stamp_ns, color)
        disc.pose.position = _point(xy, 0.0)
        disc.scale.x = disc.scale.y = 2 * config.d_min
        disc.scale.z = 0.01
        markers.append(disc)
    links = _marker("comm_links", 0, Marker.LINE_LIST, stamp_ns,
                    ColorRGBA(r=0.3, g=0.3, b=0.9, a=0.4))
    links.scale.x = 0.005
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    i_idx, j_idx = np.nonzero(np.triu(d <= config.comm_range, k=1)
                              & present[:, None] & present[None, :])
    for i, j in zip(i_idx, j_idx, strict=True):
        links.points.extend([_point(pos[i], 0.12), _point(pos[j], 0.12)])
    markers.append(links)
    return MarkerArray(markers=markers)
