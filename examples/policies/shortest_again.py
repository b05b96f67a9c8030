"""The shortest-route policy, written against the public policy protocol (cosim.policy).

    python -m cosim run --world paper --policy examples/policies/shortest_again.py:ShortestAgain

gives the same outputs as ``--policy shortest`` (a test checks it byte for byte)."""

from cosim.planning import PlanView, Route, RouteAsk


class ShortestAgain:
    pools = True  # the matcher may give its taxis a second rider
    replan_interval_s = 0.0  # never re-plan
    match_order = None  # the scenario's matching.order

    def bind(self, env) -> None:
        pass  # nothing to set up

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        graph = view.graph
        edges = graph.path_through([(ask.edge, ask.pos_m), (ask.dest_edge, ask.dropoff_pos_m)],
                                   stop_gap_m=ask.brake_gap_m)
        length = graph.route_ride_length(edges, 0.0, float(graph.net.edge_length_m[edges[-1]]))
        return Route(edges=tuple(edges), backend="shortest", status="shortest",
                     length_m=length, shortest_length_m=length)
