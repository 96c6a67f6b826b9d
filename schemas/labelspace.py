"""Canonical semantic label space (docs/DATA_MODEL.md) shared by SynthHDD, segmentation and graphs.

Index = the uint8 value stored in segmentation label maps.  Stuff classes are
the paper's eight (Ego-Stuff graph nodes); Thing classes are the detector's.
"""
from __future__ import annotations

LABELS = (
    "background",      # 0: building / vegetation / anything else
    "sky",             # 1
    "road",            # 2
    "sidewalk",        # 3
    "crosswalk",       # 4
    "lane marking",    # 5
    "lane separator",  # 6
    "service lane",    # 7
    "traffic island",  # 8
    "traffic light",   # 9
    "traffic sign",    # 10
    "car",             # 11
    "person",          # 12
    "bicycle",         # 13
    "motorcycle",      # 14
    "bus",             # 15
    "train",           # 16
    "truck",           # 17
)
LABEL_INDEX = {name: i for i, name in enumerate(LABELS)}
IGNORE = 255  # unlabelled pixels

# Ego-Stuff graph nodes, in node order (paper: 8 classes)
STUFF_CLASSES = (
    "crosswalk",
    "lane marking",
    "lane separator",
    "road",
    "service lane",
    "traffic island",
    "traffic light",
    "traffic sign",
)
STUFF_INDEX = tuple(LABEL_INDEX[name] for name in STUFF_CLASSES)

# Thing classes, in detector class-id order (0..6)
THING_CLASSES = ("car", "person", "bicycle", "motorcycle", "bus", "train", "truck")
THING_INDEX = {name: i for i, name in enumerate(THING_CLASSES)}
