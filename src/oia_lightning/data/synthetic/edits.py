"""Counterfactual scenes: one object of a scene changed, everything else kept, relabelled by the rules.

:func:`edit_scene` makes the edited copy of a scene for one of :data:`EDIT_KINDS`, or None when the
scene has nothing to edit that way:

=====================  ==============================================================================
kind                   the edit
=====================  ==============================================================================
``remove_cause``       the first drawn thing (agent, light or sign) that makes an object-caused
                       explanation true (``labels.OBJECT_CAUSED``, in label order) is taken away
``switch_light``       the first facing traffic light that is red turns green, or green turns red
                       (a green light's turn arrow goes with it)
``move_front_car``     the nearest vehicle in the ego lane moves, at the same depth, to a side lane
                       (the left one if the road has it, else the right one)
``remove_bystander``   the first drawn thing that causes no explanation and whose removal changes
                       no label is taken away (agents first, then signs, then lights)
=====================  ==============================================================================

The copy keeps the scene's ``detail_seed``, so it renders with the same background, markings and
noise: only the edited object and what it hid change in the frame. Its labels are decided again by
:func:`~oia_lightning.data.synthetic.rules.decide`, never carried over: an edit may change the
actions and explanations (``remove_cause``, ``switch_light``, ``move_front_car`` mostly do) or leave
them (``remove_bystander`` by construction).
"""

from __future__ import annotations

from dataclasses import replace

from oia_lightning.data.synthetic.rules import decide
from oia_lightning.data.synthetic.scene import EGO, LEFT, RIGHT, VEHICLES, Scene
from oia_lightning.labels import EXPLANATION_KEYS, OBJECT_CAUSED

EDIT_KINDS = ("remove_cause", "switch_light", "move_front_car", "remove_bystander")
_OBJECT_CAUSED_KEYS = tuple(EXPLANATION_KEYS[i] for i in OBJECT_CAUSED)
_FIELDS = {"agent": "agents", "sign": "signs", "light": "lights"}


def without(scene: Scene, source: str) -> Scene:
    """``scene`` without the thing ``source`` names (``"agent:<i>"``, ``"sign:<i>"``, ``"light:<i>"``)."""
    what, index = source.split(":")
    things = getattr(scene, _FIELDS[what])
    return replace(scene, **{_FIELDS[what]: things[: int(index)] + things[int(index) + 1 :]})


def _remove_cause(scene: Scene) -> Scene | None:
    reasons = decide(scene)[1]
    for key in _OBJECT_CAUSED_KEYS:
        drawn = [s for s in reasons.get(key, ()) if s.split(":")[0] in _FIELDS]
        if drawn:
            return without(scene, drawn[0])
    return None


def _switch_light(scene: Scene) -> Scene | None:
    for i, light in enumerate(scene.lights):
        if light.facing and light.state in ("red", "green"):
            switched = (
                replace(light, state="green", arrow=None)
                if light.state == "red"
                else replace(light, state="red", arrow=None)
            )
            return replace(scene, lights=scene.lights[:i] + (switched,) + scene.lights[i + 1 :])
    return None


def _move_front_car(scene: Scene) -> Scene | None:
    ahead = sorted((a.z, i) for i, a in enumerate(scene.agents) if a.region == EGO)
    if not ahead or scene.agents[ahead[0][1]].kind not in VEHICLES:
        return None
    side, lane = (LEFT, scene.road.left) if scene.road.left is not None else (RIGHT, scene.road.right)
    if lane is None:
        return None
    i = ahead[0][1]
    moved = replace(scene.agents[i], region=side, offset=0.0, turning=None, oncoming=lane.oncoming)
    return replace(scene, agents=scene.agents[:i] + (moved,) + scene.agents[i + 1 :])


def _remove_bystander(scene: Scene) -> Scene | None:
    actions, reasons = decide(scene)
    causing = {s for sources in reasons.values() for s in sources}
    labels = (actions, set(reasons))
    for what, field in _FIELDS.items():
        for i in range(len(getattr(scene, field))):
            source = f"{what}:{i}"
            if source in causing:
                continue
            edited = without(scene, source)
            after, why = decide(edited)
            if (after, set(why)) == labels:
                return edited
    return None


_EDITS = {
    "remove_cause": _remove_cause,
    "switch_light": _switch_light,
    "move_front_car": _move_front_car,
    "remove_bystander": _remove_bystander,
}


def edit_scene(scene: Scene, kind: str) -> Scene | None:
    """The copy of ``scene`` edited as ``kind`` (one of :data:`EDIT_KINDS`, see the module
    docstring), or None when the scene has nothing to edit that way."""
    if kind not in _EDITS:
        raise ValueError(f"unknown edit {kind!r}, expected one of {EDIT_KINDS}")
    return _EDITS[kind](scene)
