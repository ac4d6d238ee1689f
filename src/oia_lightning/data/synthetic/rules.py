"""The label rules of the synthetic scenes: which actions and explanations a scene's objects, and
where they are, make true, and what makes each one true.

Label rules (decided only by :func:`decide`, which :func:`labels_for` and :func:`reasons_for` read;
"ahead" = in the ego lane, any depth; "close" = depth <= ``NEAR`` m; "facing light" = a traffic
light turned to the ego lane)

======================  ====================================================================
label                   set when
======================  ====================================================================
s_obstacle_car          a car, truck or bus ahead and close
s_obstacle_person       a pedestrian ahead and close
s_obstacle_rider        a rider (bicycle or motorcycle) ahead and close
s_obstacle_other        cones, a crate or a barrier ahead and close
s_traffic_light         a facing light is red
s_traffic_sign          a stop sign (its face, not its back) at depth <= ``STOP_SIGN_NEAR`` m
**S** (stop)            any ``s_*`` above holds
**F** (forward)         no ``s_*`` holds (so exactly one of F and S is set)
f_road_clear            F, and nothing at all ahead
f_follow_traffic        F, and a vehicle or rider ahead (then beyond ``NEAR``)
f_traffic_light_green   F, and a facing light is green
--- left (right mirrors it, with the right lane, line, arrow and turn) ---
left turn ahead         the ego lane has a left-turn arrow painted, or a facing green light
                        has a left arrow, or the nearest thing ahead is a car turning left
                        (angled to the left, left indicator lit)
left blocked            a left lane exists and anything (vehicle, rider, pedestrian,
                        obstacle) in it is close
**L** possible          not blocked, and (a left turn ahead, or a left lane whose line to the
                        ego lane is dashed)
l_on_turn_lane          L, and a left-turn arrow in the ego lane
l_front_car_turning     L, and the nearest thing ahead is a car turning left
l_traffic_light_allows  L, and a facing green light with a left arrow
no_l_obstacle           left blocked (so not L)
no_l_lane               not L, no left turn ahead and no left lane
no_l_solid_line         not L, no left turn ahead, and the line to the left lane is solid or
                        double
======================  ====================================================================

So L is possible iff no ``no_l_*`` reason holds; an ``l_*`` reason only comes with L.

The thresholds ``NEAR`` and ``STOP_SIGN_NEAR`` and the scene model are in
:mod:`oia_lightning.data.synthetic.scene`.
"""

from __future__ import annotations

from oia_lightning.data.synthetic.scene import (
    EGO,
    NEAR,
    OBSTACLES,
    PEDESTRIAN,
    RIDERS,
    STOP_SIGN_NEAR,
    VEHICLES,
    Scene,
    check_scene,
)
from oia_lightning.labels import EXPLANATION_KEYS

_STOP_KEY = {
    **{k: "s_obstacle_car" for k in VEHICLES},
    **{k: "s_obstacle_rider" for k in RIDERS},
    PEDESTRIAN: "s_obstacle_person",
    **{k: "s_obstacle_other" for k in OBSTACLES},
}


def decide(scene: Scene) -> tuple[tuple[int, ...], dict[str, tuple[str, ...]]]:
    """The explanations that hold for ``scene`` (the rules in this module's docstring), each with what
    makes it hold: the sources of the drawn things (``"agent:<i>"``, ``"light:<i>"``, ``"sign:<i>"``,
    indices into the scene, as :class:`Box` names them) or the lane line (``"line:left"``,
    ``"line:right"``: the marking between the ego lane and that side's lane). An empty tuple: the
    explanation has no single cause (an absence, as "the road is clear" or "no lane on the left",
    or the painted turn arrow, which has no label). Keys in ``EXPLANATION_KEYS`` order. Returns
    the actions too (4 ints in ``labels.ACTIONS`` order), which the same rules decide.
    """
    check_scene(scene)
    reasons: dict[str, tuple[str, ...]] = {}
    ahead = sorted(((i, a) for i, a in enumerate(scene.agents) if a.region == EGO), key=lambda t: t[1].z)
    facing = [(i, light) for i, light in enumerate(scene.lights) if light.facing]

    def add(key: str, sources: list[str]) -> None:
        reasons[key] = tuple(dict.fromkeys(reasons.get(key, ()) + tuple(sources)))

    for i, agent in ahead:
        if agent.z <= NEAR:
            add(_STOP_KEY[agent.kind], [f"agent:{i}"])
    red = [f"light:{i}" for i, light in facing if light.state == "red"]
    if red:
        add("s_traffic_light", red)
    stop_signs = [f"sign:{i}" for i, sign in enumerate(scene.signs) if sign.kind == "stop" and sign.z <= STOP_SIGN_NEAR]
    if stop_signs:
        add("s_traffic_sign", stop_signs)
    stop = bool(reasons)
    forward = not stop
    if forward:
        if not ahead:
            add("f_road_clear", [])
        traffic = [f"agent:{i}" for i, a in ahead if a.kind in VEHICLES + RIDERS]
        if traffic:
            add("f_follow_traffic", traffic)
        green = [f"light:{i}" for i, light in facing if light.state == "green"]
        if green:
            add("f_traffic_light_green", green)

    front = ahead[0] if ahead else None
    possible = {}
    for side, lane in (("left", scene.road.left), ("right", scene.road.right)):
        s = side[0]
        blockers = [f"agent:{i}" for i, a in enumerate(scene.agents) if a.region == side and a.z <= NEAR]
        blocked = lane is not None and bool(blockers)
        on_turn_lane = scene.road.arrow == side
        allowing = [f"light:{i}" for i, light in facing if light.state == "green" and light.arrow == side]
        front_turning = front is not None and front[1].kind == "car" and front[1].turning == side
        turn_ahead = on_turn_lane or bool(allowing) or front_turning
        possible[side] = not blocked and (turn_ahead or (lane is not None and lane.line == "dashed"))
        if possible[side]:
            if on_turn_lane:
                add(f"{s}_on_turn_lane", [])
            if front_turning:
                add(f"{s}_front_car_turning", [f"agent:{front[0]}"])
            if allowing:
                add(f"{s}_traffic_light_allows", allowing)
        else:
            if blocked:
                add(f"no_{s}_obstacle", blockers)
            if not turn_ahead:
                if lane is None:
                    add(f"no_{s}_lane", [])
                else:
                    add(f"no_{s}_solid_line", [f"line:{side}"])
    actions = (int(forward), int(stop), int(possible["left"]), int(possible["right"]))
    return actions, {key: reasons[key] for key in EXPLANATION_KEYS if key in reasons}


def reasons_for(scene: Scene) -> dict[str, tuple[str, ...]]:
    """The explanations that hold for ``scene``, each with the sources that make it hold (see
    :func:`decide`; an empty tuple: no single cause)."""
    return decide(scene)[1]


def labels_for(scene: Scene) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The scene's labels by the rules in this module's docstring (decided by :func:`decide`).

    Returns ``(actions, explanations)``: 4 ints in ``labels.ACTIONS`` order and 21 in
    ``labels.EXPLANATIONS`` order.
    """
    actions, reasons = decide(scene)
    explanations = tuple(int(key in reasons) for key in EXPLANATION_KEYS)
    return actions, explanations
