"""The fleet's states as ROS 2 messages (DESIGN.md's topics and frames); pure functions, no node.

Positions are metres in the site's map frame, as the trucks broadcast them; a heading becomes a yaw-only
quaternion. Nothing here talks to ROS: :mod:`tools.monitor.node` publishes what these return.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, Quaternion, TransformStamped
from nav_msgs.msg import Odometry
from std_msgs.msg import ColorRGBA, Header, String
from visualization_msgs.msg import Marker, MarkerArray

from onboard.contract.actions import action_names
from onboard.contract.messages import TruckState
from onboard.contract.site import Site

MAP_FRAME = "map"
LOADED_RGBA = (0.55, 0.35, 0.15, 1.0)  # soil brown
EMPTY_RGBA = (0.6, 0.6, 0.6, 1.0)
STALE_RGBA = (0.9, 0.1, 0.1, 0.6)
ROAD_RGBA = (0.2, 0.2, 0.2, 1.0)
SINGLE_LANE_RGBA = (0.85, 0.55, 0.0, 1.0)
NODE_RGBA = (0.1, 0.3, 0.8, 1.0)


def base_frame(truck: int) -> str:
    return f"truck_{truck}/base_link"


def truck_topic(truck: int, leaf: str) -> str:
    """``/truck_<id>/<leaf>``: ``odom``, ``pose``, ``action``."""
    return f"/truck_{truck}/{leaf}"


def stamp(t_s: float) -> Time:
    sec = math.floor(t_s)
    return Time(sec=int(sec), nanosec=min(round((t_s - sec) * 1e9), 999_999_999))


def yaw_quaternion(heading_rad: float) -> Quaternion:
    """The rotation by ``heading_rad`` about z (counter-clockwise from the map's x axis)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * heading_rad), w=math.cos(0.5 * heading_rad))


def _rgba(c: tuple[float, float, float, float]) -> ColorRGBA:
    return ColorRGBA(r=c[0], g=c[1], b=c[2], a=c[3])


def odometry(state: TruckState, t_s: float) -> Odometry:
    """Pose in ``map``; twist in the truck's own frame (its speed, signed: negative in reverse)."""
    msg = Odometry()
    msg.header = Header(stamp=stamp(t_s), frame_id=MAP_FRAME)
    msg.child_frame_id = base_frame(state.truck)
    msg.pose.pose.position = Point(x=state.x_m, y=state.y_m, z=0.0)
    msg.pose.pose.orientation = yaw_quaternion(state.heading_rad)
    msg.twist.twist.linear.x = state.speed_mps
    return msg


def transform(state: TruckState, t_s: float) -> TransformStamped:
    """``map`` → ``truck_<id>/base_link``: where the truck stands and which way it faces, for ``/tf``."""
    msg = TransformStamped()
    msg.header = Header(stamp=stamp(t_s), frame_id=MAP_FRAME)
    msg.child_frame_id = base_frame(state.truck)
    msg.transform.translation.x, msg.transform.translation.y = state.x_m, state.y_m
    msg.transform.rotation = yaw_quaternion(state.heading_rad)
    return msg


def pose(state: TruckState, t_s: float) -> PoseStamped:
    msg = PoseStamped()
    msg.header = Header(stamp=stamp(t_s), frame_id=MAP_FRAME)
    msg.pose.position = Point(x=state.x_m, y=state.y_m, z=0.0)
    msg.pose.orientation = yaw_quaternion(state.heading_rad)
    return msg


@dataclass(frozen=True)
class SiteDrawing:
    """What the site's markers need, computed once: names, segments in metres."""

    names: tuple[str, ...]  # action names
    nodes: tuple[tuple[str, float, float], ...]  # id, x, y (m)
    roads: tuple[tuple[float, float, float, float], ...]  # two-lane edges: x0, y0, x1, y1 (m)
    single_lane: tuple[tuple[float, float, float, float], ...]

    @classmethod
    def of(cls, site: Site) -> SiteDrawing:
        s = site.scale_m
        xy = {n.id: (n.xy[0] * s, n.xy[1] * s) for n in site.nodes}
        roads, single = [], []
        for e in site.edges:
            (single if e.single_lane else roads).append((*xy[e.a], *xy[e.b]))
        return cls(tuple(action_names(site)), tuple((i, x, y) for i, (x, y) in xy.items()), tuple(roads),
                   tuple(single))

    def action_name(self, action: int) -> str:
        return self.names[action] if 0 <= action < len(self.names) else f"action_{action}"


def action(drawing: SiteDrawing, state: TruckState) -> String:
    return String(data=drawing.action_name(state.action))


def _lines(ns: str, mid: int, segs: Sequence[tuple[float, float, float, float]], width: float,
           rgba: tuple[float, float, float, float], header: Header) -> Marker:
    m = Marker(header=header, ns=ns, id=mid, type=Marker.LINE_LIST, action=Marker.ADD)
    m.scale.x = width
    m.color = _rgba(rgba)
    m.pose.orientation.w = 1.0
    m.points = [Point(x=x, y=y, z=0.0) for x0, y0, x1, y1 in segs for x, y in ((x0, y0), (x1, y1))]
    return m


def site_markers(drawing: SiteDrawing, states: Mapping[int, TruckState], stale: Mapping[int, bool],
                 t_s: float) -> MarkerArray:
    """The site (roads, single-lane roads, nodes and their names) and every truck heard so far."""
    header = Header(stamp=stamp(t_s), frame_id=MAP_FRAME)
    out: list[Marker] = [
        _lines("roads", 0, drawing.roads, 0.05, ROAD_RGBA, header),
        _lines("roads", 1, drawing.single_lane, 0.09, SINGLE_LANE_RGBA, header),
    ]
    nodes = Marker(header=header, ns="nodes", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
    nodes.scale.x = nodes.scale.y = nodes.scale.z = 0.15
    nodes.color = _rgba(NODE_RGBA)
    nodes.pose.orientation.w = 1.0
    nodes.points = [Point(x=x, y=y, z=0.0) for _, x, y in drawing.nodes]
    out.append(nodes)
    for k, (name, x, y) in enumerate(drawing.nodes):
        label = Marker(header=header, ns="node_names", id=k, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, text=name)
        label.pose.position = Point(x=x, y=y + 0.2, z=0.1)
        label.pose.orientation.w = 1.0
        label.scale.z = 0.18
        label.color = _rgba(NODE_RGBA)
        out.append(label)
    for truck, s in sorted(states.items()):
        rgba = STALE_RGBA if stale.get(truck, False) else LOADED_RGBA if s.loaded else EMPTY_RGBA
        arrow = Marker(header=header, ns="trucks", id=truck, type=Marker.ARROW, action=Marker.ADD)
        arrow.pose.position = Point(x=s.x_m, y=s.y_m, z=0.05)
        arrow.pose.orientation = yaw_quaternion(s.heading_rad)
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.35, 0.15, 0.1
        arrow.color = _rgba(rgba)
        out.append(arrow)
        label = Marker(header=header, ns="truck_names", id=truck, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD,
                       text=f"truck {truck} {'loaded' if s.loaded else 'empty'} {drawing.action_name(s.action)}")
        label.pose.position = Point(x=s.x_m, y=s.y_m + 0.3, z=0.2)
        label.pose.orientation.w = 1.0
        label.scale.z = 0.15
        label.color = _rgba(rgba)
        out.append(label)
    return MarkerArray(markers=out)


def diagnostics(drawing: SiteDrawing, site: Site, expected: Sequence[int], states: Mapping[int, TruckState],
                ages_s: Mapping[int, float], stale_s: float, t_s: float) -> DiagnosticArray:
    """One status per expected truck: OK while its state is fresh, STALE after ``stale_s`` or if never heard."""
    graph = site.graph
    out = DiagnosticArray(header=Header(stamp=stamp(t_s), frame_id=MAP_FRAME))
    for truck in expected:
        st = DiagnosticStatus(name=f"coophaul/truck_{truck}", hardware_id=f"truck_{truck}")
        s = states.get(truck)
        if s is None:
            st.level, st.message = DiagnosticStatus.STALE, "never heard"
        else:
            age = ages_s.get(truck, math.inf)
            fresh = age <= stale_s
            st.level = DiagnosticStatus.OK if fresh else DiagnosticStatus.STALE
            st.message = "ok" if fresh else f"no state for {age:.1f} s"
            cell = graph.cell_name(site, s.cell) if 0 <= s.cell < graph.n_cells else "off the map"
            st.values = [KeyValue(key=k, value=v) for k, v in (
                ("cell", cell), ("loaded", str(s.loaded).lower()), ("in_service", str(s.in_service).lower()),
                ("action", drawing.action_name(s.action)), ("delivered", str(s.delivered)),
                ("speed_mps", f"{s.speed_mps:.2f}"), ("age_s", f"{age:.2f}"))]
        out.status.append(st)
    return out


def estop_status(engaged: bool | None, sent: int) -> DiagnosticStatus:
    """The monitor's own e-stop: ERROR while it holds the fleet stopped, OK otherwise."""
    st = DiagnosticStatus(name="coophaul/monitor_estop", hardware_id="monitor")
    st.level = DiagnosticStatus.ERROR if engaged else DiagnosticStatus.OK
    st.message = {None: "not used", True: "engaged: every truck held", False: "released"}[engaged]
    st.values = [KeyValue(key="sent", value=str(sent))]
    return st
