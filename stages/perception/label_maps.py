"""Map a segmentation model's own class names onto the canonical label space.

A model loaded by the `hf` backend names its classes in ``config.id2label``;
public road-scene models use the Cityscapes names ("road", "rider" ...), the
Mapillary Vistas v1.2 display names ("Lane Marking - Crosswalk", "Traffic Sign
(Front)" ...) or the Mapillary Vistas v2.0 hierarchical names
("construction--flat--traffic-island", "marking--discrete--crosswalk-zebra" ...).
The paper's Stuff classes (lane separator, traffic island) only exist in v2.0.

Lookup: a name is normalised (lower case, "_" -> " ", spaces squeezed) and
looked up in :data:`NAME_TABLE`; a v2.0 hierarchical name that is not listed
falls back to :data:`PREFIX_RULES` (longest matching prefix wins).  Anything
else maps to ``background`` and is reported by :func:`build_lut` so a user
sees which model classes were dropped.

Choices: riders (Cityscapes "rider", Mapillary bicyclist/motorcyclist) are
``person`` (the Thing a driver reacts to is the human); curbs and curb cuts are
``sidewalk``; bike lanes, parking and driveways are ``road``; "On Rails" is
``train``; caravans and trailers are ``truck``; poles, walls, fences,
vegetation, terrain are ``background``.
"""
from __future__ import annotations

import re
from typing import Mapping

import numpy as np

from schemas.labelspace import LABEL_INDEX, LABELS

BACKGROUND = "background"

# Cityscapes (19 train classes + the common extras)
CITYSCAPES = {
    "road": "road", "sidewalk": "sidewalk", "building": BACKGROUND, "wall": BACKGROUND,
    "fence": BACKGROUND, "pole": BACKGROUND, "traffic light": "traffic light",
    "traffic sign": "traffic sign", "vegetation": BACKGROUND, "terrain": BACKGROUND, "sky": "sky",
    "person": "person", "rider": "person", "car": "car", "truck": "truck", "bus": "bus",
    "train": "train", "motorcycle": "motorcycle", "bicycle": "bicycle",
    "parking": "road", "rail track": "background", "guard rail": BACKGROUND, "bridge": BACKGROUND,
    "tunnel": BACKGROUND, "polegroup": BACKGROUND, "caravan": "truck", "trailer": "truck",
    "license plate": "car", "unlabeled": BACKGROUND, "ego vehicle": BACKGROUND,
    "ground": BACKGROUND, "dynamic": BACKGROUND, "static": BACKGROUND,
}

# Mapillary Vistas v1.2 display names (66 classes)
MAPILLARY_V12 = {
    "bird": BACKGROUND, "ground animal": BACKGROUND, "curb": "sidewalk", "fence": BACKGROUND,
    "guard rail": BACKGROUND, "barrier": BACKGROUND, "wall": BACKGROUND, "bike lane": "road",
    "crosswalk - plain": "crosswalk", "curb cut": "sidewalk", "parking": "road",
    "pedestrian area": "sidewalk", "rail track": BACKGROUND, "road": "road",
    "service lane": "service lane", "sidewalk": "sidewalk", "bridge": BACKGROUND,
    "building": BACKGROUND, "tunnel": BACKGROUND, "person": "person", "bicyclist": "person",
    "motorcyclist": "person", "other rider": "person", "lane marking - crosswalk": "crosswalk",
    "lane marking - general": "lane marking", "mountain": BACKGROUND, "sand": BACKGROUND,
    "sky": "sky", "snow": BACKGROUND, "terrain": BACKGROUND, "vegetation": BACKGROUND,
    "water": BACKGROUND, "banner": BACKGROUND, "bench": BACKGROUND, "bike rack": BACKGROUND,
    "billboard": BACKGROUND, "catch basin": "road", "cctv camera": BACKGROUND,
    "fire hydrant": BACKGROUND, "junction box": BACKGROUND, "mailbox": BACKGROUND,
    "manhole": "road", "phone booth": BACKGROUND, "pothole": "road", "street light": BACKGROUND,
    "pole": BACKGROUND, "traffic sign frame": "traffic sign", "utility pole": BACKGROUND,
    "traffic light": "traffic light", "traffic sign (back)": "traffic sign",
    "traffic sign (front)": "traffic sign", "trash can": BACKGROUND, "bicycle": "bicycle",
    "boat": BACKGROUND, "bus": "bus", "car": "car", "caravan": "truck", "motorcycle": "motorcycle",
    "on rails": "train", "other vehicle": "car", "trailer": "truck", "truck": "truck",
    "wheeled slow": BACKGROUND, "car mount": BACKGROUND, "ego vehicle": BACKGROUND,
    "unlabeled": BACKGROUND,
}

# Mapillary Vistas v2.0 hierarchical names that the prefix rules would get wrong
MAPILLARY_V20 = {
    "construction--flat--road": "road",
    "construction--flat--road-shoulder": "road",
    "construction--flat--service-lane": "service lane",
    "construction--flat--traffic-island": "traffic island",
    "construction--flat--crosswalk-plain": "crosswalk",
    "construction--flat--sidewalk": "sidewalk",
    "construction--flat--pedestrian-area": "sidewalk",
    "construction--flat--curb-cut": "sidewalk",
    "construction--flat--bike-lane": "road",
    "construction--flat--parking": "road",
    "construction--flat--parking-aisle": "road",
    "construction--flat--driveway": "road",
    "construction--flat--rail-track": BACKGROUND,
    "construction--barrier--curb": "sidewalk",
    "construction--barrier--separator": "lane separator",
    "construction--barrier--road-median": "lane separator",
    "marking--discrete--crosswalk-zebra": "crosswalk",
    "marking-only--discrete--crosswalk-zebra": "crosswalk",
    "object--vehicle--on-rails": "train",
    "object--vehicle--caravan": "truck",
    "object--vehicle--trailer": "truck",
    "object--vehicle--other-vehicle": "car",
    "object--vehicle--wheeled-slow": BACKGROUND,
    "object--vehicle--boat": BACKGROUND,
    "object--traffic-sign--frame": "traffic sign",
    "object--support--traffic-sign-frame": "traffic sign",
    "void--car-mount": BACKGROUND,
    "void--ego-vehicle": BACKGROUND,
}

# v2.0 prefixes: the longest matching one wins
PREFIX_RULES = (
    ("marking--", "lane marking"),
    ("marking-only--", "lane marking"),
    ("object--traffic-light--", "traffic light"),
    ("object--traffic-sign--", "traffic sign"),
    ("object--vehicle--car", "car"),
    ("object--vehicle--bus", "bus"),
    ("object--vehicle--truck", "truck"),
    ("object--vehicle--bicycle", "bicycle"),
    ("object--vehicle--motorcycle", "motorcycle"),
    ("human--", "person"),
    ("nature--sky", "sky"),
    ("construction--flat--", "road"),
)


def normalise(name: str) -> str:
    """Canonical spelling for lookup: lower case, '_' as space, single spaces."""
    return re.sub(r"\s+", " ", str(name).strip().lower().replace("_", " "))


NAME_TABLE: dict[str, str] = {}
for _table in (CITYSCAPES, MAPILLARY_V12, MAPILLARY_V20):
    for _name, _label in _table.items():
        NAME_TABLE[normalise(_name)] = _label
# the canonical names map to themselves (a model trained on SynthHDD's own labels)
for _label in LABELS:
    NAME_TABLE.setdefault(normalise(_label), _label)
assert all(v in LABEL_INDEX for v in NAME_TABLE.values())


def canonical_label(name: str) -> str | None:
    """Canonical label for a model class name, or None when unknown."""
    key = normalise(name)
    if key in NAME_TABLE:
        return NAME_TABLE[key]
    best = None
    for prefix, label in PREFIX_RULES:
        if key.startswith(prefix) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, label)
    return best[1] if best else None


def build_lut(id2label: Mapping[int | str, str]) -> tuple[np.ndarray, list[str]]:
    """Lookup table model class id -> canonical index, plus the unknown names.

    Returns ``lut`` (n,) uint8 with n = max id + 1 (ids missing from
    ``id2label`` map to background) and the sorted list of names that were not
    recognised (mapped to background).
    """
    if not id2label:
        raise ValueError("model config has an empty id2label; cannot map its classes")
    ids = {int(k): v for k, v in id2label.items()}
    lut = np.full(max(ids) + 1, LABEL_INDEX[BACKGROUND], dtype=np.uint8)
    unknown = []
    for i, name in ids.items():
        label = canonical_label(name)
        if label is None:
            unknown.append(str(name))
            label = BACKGROUND
        lut[i] = LABEL_INDEX[label]
    return lut, sorted(set(unknown))
