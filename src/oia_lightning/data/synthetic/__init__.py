"""Procedural first-person road scenes, written in the layout and formats of the BDD-OIA release.

This is the project's built-in data: the demo and the tests run on it. It is not a stand-in
for BDD-OIA, but its labels are decided by objects *and where they are* (which lane, how far),
so a model cannot read them off one global colour: red cars, red signs that are not stop
signs, pedestrians on the sidewalk, cars far away or in other lanes and varying light are
all drawn as distractors.

What :func:`generate` writes (the released layout, docs/BDD-OIA-FACTS.md section 1)::

    <out>/data/<8 hex>-<8 hex>.jpg                    one flat image folder for all splits
    <out>/{train,val,test}_25k_images_actions.json    {"images": [...], "annotations": [...]}
    <out>/{train,val,test}_25k_images_reasons.json    [{"file_name", "reason"}], another order
    <out>/labels/det_20/det_{train,val,test}.json     BDD100K detection boxes (section 7)
    <out>/labels/lane/polygons/lane_{train,val,test}.json   BDD100K lane markings
    <out>/labels/causes/causes_{train,val,test}.json   what makes each explanation true
    <out>/labels/edits/edits_{test,sealed}_edits.json  each counterfactual copy's original and edit
    <out>/README.md

and the same files for the splits ``sealed`` (the sealed test split: a random stream of its own)
and ``test_edits`` / ``sealed_edits`` (the counterfactual copies of those two, made by
:mod:`oia_lightning.data.synthetic.edits`).

The detection boxes are at ``detection_labels_path(out, split)``: a list of frames
``{"name", "attributes", "labels": [{"id", "category", "box2d": {"x1","y1","x2","y2"},
"attributes": {"occluded", "truncated", "trafficLightColor"}}]}``, one box per drawn object of a
``labels.DETECTION_CLASSES`` class (a rider gives two: the person, "rider", and the
"bicycle"/"motorcycle"). Cones, crates and barriers ("obstacle: others") get no box: BDD100K
has no class for them, so, as with the real data, only the global view can see them.

The lane markings are at ``lanes.lane_labels_path(out, split)``, in BDD100K's lane format (read by
:func:`oia_lightning.data.lanes.read_lane_labels`): a list of frames ``{"name", "labels": [{"id",
"category", "attributes": {"laneDirection", "laneStyle", "laneTypes"}, "poly2d": [{"vertices",
"types", "closed": false}]}]}``, every frame of the split listed (``"labels": []`` when none is in
view). :func:`lane_markings` computes them from the scene, one label per painted marking: the road
edge lines ("single white", solid), the line between the ego lane and each side lane ("single
white"/"single yellow" dashed or solid, or "double white"/"double yellow" as one curve at the centre
of the pair), the stop line ("single white", vertical) and the crosswalk ("crosswalk", vertical,
dashed: two labels, its near and its far edge). A dashed line is one curve over its whole extent,
gaps included, as BDD100K draws them. Ego-lane arrows are not lane markings and get none. Vertices
are the markings' centre lines, projected as painted and clipped to the image; a marking out of
frame gets no label, one hidden by a vehicle or the bonnet keeps its label.

The causes are at ``causes.causes_path(out, split)`` (:mod:`oia_lightning.data.causes`): for every
explanation that is on, the boxes and lane markings that make it true by the label rules
(:func:`reasons_for`), or ``null`` when it has no single cause. BDD-OIA has no such file.

The label rules, with the table of what sets each action and explanation, are the docstring of
:mod:`oia_lightning.data.synthetic.rules`, next to the code that decides them.

Geometry is in metres and normalised image units, so one scene renders alike at any size:
a pinhole camera 1.4 m above a flat road, focal length ``FOCAL`` image widths, horizon at
``Scene.horizon`` of the height. ``Agent.z`` is the depth of an object's near end.

Quirks of the release mirrored here (the reader handles both): about ``CONFUSE_RATE`` of the
images carry the confuse bit (the reader drops them by default); the train image at position
``ALL_ZERO_INDEX`` has an all-zero action row (its reasons are kept). The annotation list is
shuffled against the image list (join by ``id``) and the reasons are sorted by file name
(join by ``file_name``); neither is ever in image order.
Images are deterministic for a seed: image ``i`` of a split is drawn from
``numpy.random.default_rng([seed, split number, i])`` (:func:`sample_image`), so it does not
depend on the other splits' sizes.

The modules (everything other code uses is importable from the package itself):

===============  ===================================================================================
``scene``        the scene model: constants, the dataclasses, where each region lies, check_scene
``rules``        the label rules: decide, labels_for, reasons_for
``sampling``     random scenes: sample_scene
``painter``      drawing primitives: the projection, billboards, oriented boxes
``draw``         vehicles, pedestrians, riders, obstacles, signs and traffic lights
``rendering``    background, road markings and render, which draws a whole scene and its boxes
``lane_labels``  the BDD100K lane labels of the painted markings: lane_markings
``edits``        the counterfactual copies: edit_scene, EDIT_KINDS
``writing``      the dataset writer: sample_image, generate, detection_labels_path
===============  ===================================================================================
"""

from __future__ import annotations

from oia_lightning.data.synthetic.lane_labels import lane_markings
from oia_lightning.data.synthetic.rendering import render
from oia_lightning.data.synthetic.rules import labels_for, reasons_for
from oia_lightning.data.synthetic.sampling import sample_scene
from oia_lightning.data.synthetic.scene import (
    AGENT_KINDS,
    BOX_CATEGORIES,
    CAMERA_HEIGHT,
    EGO,
    FOCAL,
    LEFT,
    LEFT_SIDEWALK,
    LINE_KINDS,
    NEAR,
    OBSTACLES,
    PEDESTRIAN,
    REGIONS,
    RIDERS,
    RIGHT,
    RIGHT_SIDEWALK,
    SIGN_KINDS,
    STOP_SIGN_NEAR,
    VEHICLES,
    Agent,
    Box,
    Light,
    Road,
    Scene,
    SideLane,
    Sign,
    check_scene,
    region_x,
    road_edges,
)
from oia_lightning.data.synthetic.writing import (
    ALL_ZERO_INDEX,
    CONFUSE_RATE,
    DETECTION_FILE,
    IMAGE_DIR,
    JPEG_QUALITY,
    SyntheticImage,
    detection_labels_path,
    generate,
    sample_image,
)

__all__ = [
    "Agent",
    "Box",
    "Light",
    "Road",
    "Scene",
    "SideLane",
    "Sign",
    "SyntheticImage",
    "check_scene",
    "detection_labels_path",
    "generate",
    "labels_for",
    "lane_markings",
    "render",
    "sample_image",
    "sample_scene",
]
