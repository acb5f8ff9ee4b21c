"""The join gate: a match that would join two pieces of the map needs a second agreeing match
and must fit the GPS-anchored estimate; matches inside one piece pass straight through."""

from __future__ import annotations

import numpy as np

from agent.geometry import relative
from agent.mapbuilder.matcher.joins import (
    Candidate,
    JoinGate,
    JoinOptions,
    components,
    strongest_per_piece,
)
from agent.mapbuilder.optimizer import PoseGraph, SpaOptimizer, SpaOptions
from protocol.submap import SubmapId

ODO = np.diag([400.0, 400.0, 2500.0])
MATCH = np.diag([400.0, 400.0, 2500.0])
GPS = np.diag([1 / 2.0**2, 1 / 2.0**2, 1 / 0.17**2])


def two_robots(offset=(0.0, 0.0)) -> tuple[PoseGraph, dict]:
    """r1 and r2 drive side by side (r2 3 m north), each a chain of 4 submaps anchored by GPS
    priors that are ``offset`` off for r2; returns the graph and the true poses."""
    g = PoseGraph()
    truth = {}
    for robot, y in (("r1", 0.0), ("r2", 3.0)):
        for k in range(4):
            sid = SubmapId(robot, k)
            truth[sid] = np.array([4.0 * k, y, 0.0])
            shift = np.array([*offset, 0.0]) if robot == "r2" else np.zeros(3)
            g.add_node(sid, truth[sid] + shift)
            g.add_prior(sid, truth[sid] + shift, GPS, kind="gps")
            if k:
                g.add_edge(SubmapId(robot, k - 1), sid, np.array([4.0, 0.0, 0.0]), ODO)
    SpaOptimizer(SpaOptions()).optimize(g)
    return g, truth


def cand(truth, t, s, shift=(0.0, 0.0)) -> Candidate:
    z = relative(truth[t], truth[s]) + np.array([*shift, 0.0])
    return Candidate(t, s, z, MATCH, 0.5)


def test_a_first_join_waits_for_a_second_agreeing_match() -> None:
    g, truth = two_robots(offset=(2.0, -1.5))  # r2's GPS 2.5 m off: within its uncertainty
    gate = JoinGate()
    a = cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))
    assert gate.offer(g, a) == [] and gate.counts.held == 1
    # another source submap of r2, same correction: both are accepted together
    b = cand(truth, SubmapId("r1", 2), SubmapId("r2", 2))
    assert gate.offer(g, b) == [a, b] and not gate.pending
    # the same source again does not count as independent evidence
    gate2 = JoinGate()
    gate2.offer(g, a)
    assert gate2.offer(g, cand(truth, SubmapId("r1", 2), SubmapId("r2", 1))) == []


def test_weak_agreeing_matches_wait_for_more_evidence() -> None:
    g, truth = two_robots()
    gate = JoinGate(JoinOptions(min_evidence=0.3))
    weak = [Candidate(c.target, c.source, c.z, c.information, 0.1) for c in (
        cand(truth, SubmapId("r1", k), SubmapId("r2", k)) for k in (1, 2, 3))]
    assert gate.offer(g, weak[0]) == [] and gate.offer(g, weak[1]) == []  # 0.2 < 0.3
    assert len(gate.pending) == 2 and gate.counts.joined == 0
    # a third agreeing match tops the evidence up (0.3): all three join the pieces
    joined = gate.offer(g, weak[2])
    assert {c.source for c in joined} == {SubmapId("r2", k) for k in (1, 2, 3)}
    assert joined[-1] is weak[2] and not gate.pending
    # two strong ones need no third
    gate2 = JoinGate(JoinOptions(min_evidence=0.3))
    a, b = (cand(truth, SubmapId("r1", k), SubmapId("r2", k)) for k in (1, 2))
    assert gate2.offer(g, a) == [] and gate2.offer(g, b) == [a, b]


def test_disagreeing_matches_are_held_not_joined() -> None:
    g, truth = two_robots()
    gate = JoinGate()
    assert gate.offer(g, cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))) == []
    wrong = cand(truth, SubmapId("r1", 2), SubmapId("r2", 2), shift=(1.5, 0.0))
    assert gate.offer(g, wrong) == [] and len(gate.pending) == 2


def test_a_look_alike_place_far_from_the_anchored_estimate_is_gated() -> None:
    g, truth = two_robots()
    gate = JoinGate()
    for k in (1, 2):  # two agreeing matches, both 11.5 m off (identical rooms)
        assert gate.offer(g, cand(truth, SubmapId("r1", k), SubmapId("r2", k),
                                  shift=(11.5, 0.0))) == []
    assert gate.counts.gated == 2 and not gate.pending


def test_matches_inside_one_piece_pass_and_joined_pieces_drop_held_matches() -> None:
    g, truth = two_robots()
    gate = JoinGate()
    inside = cand(truth, SubmapId("r1", 0), SubmapId("r1", 3))
    assert gate.offer(g, inside) == [inside]
    held = cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))
    gate.offer(g, held)
    g.add_edge(SubmapId("r1", 3), SubmapId("r2", 3), relative(truth[SubmapId("r1", 3)],
               truth[SubmapId("r2", 3)]), MATCH, kind="match")
    assert len(set(components(g).values())) == 1
    later = cand(truth, SubmapId("r1", 2), SubmapId("r2", 2))
    assert gate.offer(g, later) == [later] and not gate.pending


def test_without_anchors_only_agreement_decides() -> None:
    g = PoseGraph()
    for robot, x0 in (("r1", 0.0), ("r2", 500.0)):  # r2 in its own frame, far away
        for k in range(3):
            g.add_node(SubmapId(robot, k), np.array([x0 + 4.0 * k, 0.0, 0.0]))
            if k:
                g.add_edge(SubmapId(robot, k - 1), SubmapId(robot, k),
                           np.array([4.0, 0.0, 0.0]), ODO)
    g.set_fixed(SubmapId("r1", 0))
    z = np.array([0.0, 3.0, 0.0])
    gate = JoinGate(JoinOptions(require_agreement=False))
    c = Candidate(SubmapId("r1", 1), SubmapId("r2", 1), z, MATCH, 0.4)
    assert gate.offer(g, c) == [c]  # r2 unanchored: nothing to contradict


def far_pieces(x0: float = 5000.0) -> tuple[PoseGraph, dict]:
    """r1 near the origin, r2's piece parked ``x0`` m away in its own frame (unanchored, each
    piece's first node fixed as its gauge); returns the graph and the true poses (r2 3 m north
    of r1, both in r1's frame)."""
    g = PoseGraph()
    truth = {}
    for robot, y, park in (("r1", 0.0, 0.0), ("r2", 3.0, x0)):
        for k in range(4):
            sid = SubmapId(robot, k)
            truth[sid] = np.array([4.0 * k, y, 0.0])
            g.add_node(sid, truth[sid] + np.array([park, -y, 0.0]))
            if k:
                g.add_edge(SubmapId(robot, k - 1), sid, np.array([4.0, 0.0, 0.0]), ODO)
        g.set_fixed(SubmapId(robot, 0))
    return g, truth


def test_agreement_is_judged_where_the_matches_act_not_at_the_graph_origin() -> None:
    # two true joins whose headings differ by 0.3 deg (matcher noise): compared as graph-frame
    # transforms of a piece parked 5 km away that reads as 26 m; at the sources it is 1-2 cm
    g, truth = far_pieces()
    gate = JoinGate(JoinOptions(fixed_nodes_anchor=False))
    a = cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))
    b = cand(truth, SubmapId("r1", 2), SubmapId("r2", 2))
    b = Candidate(b.target, b.source, b.z + np.array([0.0, 0.0, np.radians(0.3)]), MATCH, 0.5)
    assert gate.offer(g, a) == []
    assert gate.offer(g, b) == [a, b]


def test_a_mate_matched_the_other_way_round_agrees_and_a_wrong_one_does_not() -> None:
    g, truth = far_pieces()
    gate = JoinGate(JoinOptions(fixed_nodes_anchor=False))
    a = cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))
    gate.offer(g, a)
    # r1's submap as the source, r2's as the target: it moves r1's piece, so it is inverted
    back = cand(truth, SubmapId("r2", 3), SubmapId("r1", 3))
    assert gate.offer(g, back) == [a, back]
    gate = JoinGate(JoinOptions(fixed_nodes_anchor=False))
    gate.offer(g, a)
    wrong = cand(truth, SubmapId("r2", 3), SubmapId("r1", 3), shift=(1.0, 0.0))
    assert gate.offer(g, wrong) == [] and len(gate.pending) == 2


def test_fixed_gauges_are_not_anchors_when_told_so() -> None:
    g, truth = far_pieces()
    anchored = JoinGate()  # fixed nodes anchor: the parked piece contradicts every join
    for k in (1, 2):
        anchored.offer(g, cand(truth, SubmapId("r1", k), SubmapId("r2", k)))
    assert anchored.counts.gated == 2
    gauges = JoinGate(JoinOptions(fixed_nodes_anchor=False))
    for k in (1, 2):
        gauges.offer(g, cand(truth, SubmapId("r1", k), SubmapId("r2", k)))
    assert gauges.counts.joined == 1


def test_a_vetoed_pair_keeps_the_mate_held() -> None:
    g, truth = far_pieces()
    gate = JoinGate(JoinOptions(fixed_nodes_anchor=False))
    a = cand(truth, SubmapId("r1", 1), SubmapId("r2", 1))
    gate.offer(g, a)
    b = cand(truth, SubmapId("r1", 2), SubmapId("r2", 2))
    assert gate.offer(g, b, confirm=lambda mate, c: False) == []
    assert gate.counts.vetoed == 1 and gate.pending == [a]
    c = cand(truth, SubmapId("r1", 3), SubmapId("r2", 3))
    assert gate.offer(g, c, confirm=lambda mate, c: mate is a) == [a, c]


def test_a_source_speaks_by_its_best_proposal_to_each_piece() -> None:
    # r3/7 proposes three places in r1's piece (a look-alike corridor repeats) and one in r2's:
    # only the best of each piece goes on, the strongest first
    src = SubmapId("r3", 7)
    z = np.zeros(3)

    def c(robot: str, seq: int, score: float) -> Candidate:
        return Candidate(SubmapId(robot, seq), src, z, MATCH, score)

    weak, best, other, r2 = c("r1", 11, 0.38), c("r1", 118, 0.57), c("r1", 54, 0.37), \
        c("r2", 4, 0.20)
    out = strongest_per_piece([weak, r2, best, other], lambda sid: sid.robot)
    assert out == [best, r2]
    assert strongest_per_piece([], lambda sid: sid.robot) == []
