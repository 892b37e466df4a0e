"""Where every streamed quantity lives in Rerun, and the default screen laid out like the paper.

Entity paths mirror the system (timeline ``step``, one row per step k = 0..T)::

    leader/x0                      x0(k)                      (n0 series)
    leader/y0                      y0(k) = C0 x0(k)            (q series)
    followers/<i>/x                x_i(k)   (Fig. 4 for i = 2)
    followers/<i>/w                w_i(k)   (Fig. 2b for i = 2)
    followers/<i>/y                y_i(k)
    followers/<i>/e                e_i(k) = y_i(k) - y0(k)     (Fig. 3)
    followers/<i>/observer_error   ||w~_i(k)|| = ||x0(k) - w_i(k)||_2   (Fig. 2a)
    followers/<i>/min_x            min_j x_ij(k)               (positivity at a glance)
    followers/<i>/negative         the most negative entry of x_i, w_i or eta_i, only at steps with one
    followers/<i>/u                u_i(k), k < T
    followers/<i>/eta              eta_i(k) (output feedback only)
    graph                          GraphEdges of G_sigma(k) and its GraphNodes, logged when either
                                   changes: the agents (an absent follower grey, "i absent") and a red
                                   ✕ beside each arc of G_sigma(k) not used at step k (node id "j→i")
    events                         TextLog: graph switches, negative entries, fault events
    run/info                       static TextDocument: scenario, N, mu, controller, check results

This module imports no rerun at import time: ``EntityPaths`` is plain data, and only
``build_blueprint`` imports ``rerun.blueprint`` when it is called.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from poscon.shared.model.scenario import Scenario

LEADER = "0"
"""Graph node id of the leader."""
TIMELINE = "step"
"""The one timeline: step k."""

# One color per follower, reused in every view so follower i looks the same everywhere
# (matplotlib's tab10 without the red, which is kept for negative-entry markers).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
LEADER_COLOR = (255, 190, 40)
"""Amber: readable on the dark and the light theme."""
NEGATIVE_COLOR = (214, 39, 40)
DROPPED_COLOR = (214, 39, 40)
"""The ✕ beside an unused arc."""
ABSENT_COLOR = (90, 90, 90)
"""An absent (crashed) follower's node."""


def follower_color(index: int) -> tuple[int, int, int]:
    """Color of the follower at position ``index`` in ``scenario.followers``."""
    return PALETTE[index % len(PALETTE)]


@dataclass(frozen=True)
class FollowerPaths:
    """Entity paths of one follower."""

    root: str
    """followers/<i>: a Clear here (recursive) breaks all its lines where its absence starts."""
    x: str
    w: str
    y: str
    e: str
    observer_error: str
    min_x: str
    negative: str
    u: str
    eta: str


@dataclass(frozen=True)
class EntityPaths:
    """Every entity path the sink writes and the blueprint shows, built from the scenario once."""

    x0: str
    y0: str
    followers: dict[int, FollowerPaths]
    graph: str
    events: str
    info: str
    focus: int
    """The follower shown alone in Figs. 2b and 4: 2 as in the paper, or the first id if there is no 2."""

    @staticmethod
    def for_ids(ids: tuple[int, ...]) -> "EntityPaths":
        def fp(i: int) -> FollowerPaths:
            b = f"followers/{i}"
            return FollowerPaths(root=b, x=f"{b}/x", w=f"{b}/w", y=f"{b}/y", e=f"{b}/e",
                                 observer_error=f"{b}/observer_error", min_x=f"{b}/min_x",
                                 negative=f"{b}/negative", u=f"{b}/u", eta=f"{b}/eta")

        return EntityPaths(
            x0="leader/x0", y0="leader/y0", followers={i: fp(i) for i in ids},
            graph="graph", events="events", info="run/info",
            focus=2 if 2 in ids else ids[0],
        )


def node_positions(ids: tuple[int, ...], radius: float = 120.0) -> dict[str, tuple[float, float]]:
    """Fixed node positions, so that a graph switch moves edges, never nodes.

    The leader sits in the centre, the followers on a circle in id order, follower ids[0] on top.
    """
    pos = {LEADER: (0.0, 0.0)}
    for j, i in enumerate(ids):
        a = math.pi / 2 - 2 * math.pi * j / len(ids)
        pos[str(i)] = (radius * math.cos(a), -radius * math.sin(a))
    return pos


def marker_position(pos: dict[str, tuple[float, float]], src: str, dst: str,
                    offset: float = 14.0) -> tuple[float, float]:
    """Where the ✕ of the unused arc src -> dst goes: beside the middle of the line
    between the two nodes, on the right of the direction of travel, so that an arc and its
    reverse get a mark each and neither covers a live arrow drawn straight between them."""
    (x0, y0), (x1, y1) = pos[src], pos[dst]
    dx, dy = x1 - x0, y1 - y0
    norm = math.hypot(dx, dy) or 1.0
    return ((x0 + x1) / 2 - dy / norm * offset, (y0 + y1) / 2 + dx / norm * offset)


def dropped_id(src: int, dst: int) -> str:
    """Node id of the ✕ of the unused arc src -> dst: "2→3"."""
    return f"{src}→{dst}"


def build_blueprint(sc: "Scenario", paths: EntityPaths) -> Any:
    """The default screen: the paper's Figs. 2a, 2b, 3, 4, the graph, positivity and the event log.

    Tab "Paper figures" (3 x 3 grid)::

        Fig. 2a ||w~_i(k)||     | Fig. 2b w_2(k)        | graph G_sigma(k)
        Fig. 3 e_i(k)           | Fig. 4 x_2(k)         | positivity: min_j x_ij(k) + markers
        outputs y0(k), y_i(k)   | events (text log)     | run metadata

    Tab "Followers": one plot per follower with every series it streams.
    """
    import rerun.blueprint as rrb

    ids = sc.ids
    fps = [paths.followers[i] for i in ids]
    f = paths.focus
    figures = rrb.Grid(
        rrb.TimeSeriesView(name="Fig. 2a  observer errors ‖w̃ᵢ(k)‖",
                           contents=[p.observer_error for p in fps]),
        rrb.TimeSeriesView(name=f"Fig. 2b  observer state w_{f}(k)", contents=[paths.followers[f].w]),
        rrb.GraphView(name="Communication graph G_σ(k)", origin=paths.graph),
        rrb.TimeSeriesView(name="Fig. 3  tracking errors eᵢ(k) = yᵢ(k) − y₀(k)",
                           contents=[p.e for p in fps]),
        rrb.TimeSeriesView(name=f"Fig. 4  plant state x_{f}(k)", contents=[paths.followers[f].x]),
        rrb.TimeSeriesView(name="Positivity: min_j x_ij(k), × = negative entry",
                           contents=[p.min_x for p in fps] + [p.negative for p in fps]),
        rrb.TimeSeriesView(name="Outputs y₀(k) and yᵢ(k)", contents=[paths.y0] + [p.y for p in fps]),
        rrb.TextLogView(name="Events", origin=paths.events),
        rrb.TextDocumentView(name="Run", origin=paths.info),
        grid_columns=3,
        name="Paper figures",
    )
    per_follower = rrb.Grid(
        *[rrb.TimeSeriesView(name=f"Follower {i}", origin=f"followers/{i}") for i in ids],
        rrb.TimeSeriesView(name="Leader", origin="leader"),
        name="Followers",
    )
    return rrb.Blueprint(
        rrb.Tabs(figures, per_follower, active_tab=0),
        rrb.TimePanel(timeline=TIMELINE, play_state="following"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_views=False,
    )
