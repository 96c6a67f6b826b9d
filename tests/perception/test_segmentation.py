"""Segmentation backends: label-name tables, sim noise model, `hf` with a tiny random SegFormer."""
from __future__ import annotations

import socket

import numpy as np
import pytest

from schemas.labelspace import LABEL_INDEX, LABELS, STUFF_CLASSES, THING_CLASSES
from stages.perception import label_maps
from stages.perception import segmentation as seg

CITYSCAPES_19 = ("road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
                 "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
                 "motorcycle", "bicycle")
MAPILLARY_V12 = (
    "Bird", "Ground Animal", "Curb", "Fence", "Guard Rail", "Barrier", "Wall", "Bike Lane",
    "Crosswalk - Plain", "Curb Cut", "Parking", "Pedestrian Area", "Rail Track", "Road", "Service Lane",
    "Sidewalk", "Bridge", "Building", "Tunnel", "Person", "Bicyclist", "Motorcyclist", "Other Rider",
    "Lane Marking - Crosswalk", "Lane Marking - General", "Mountain", "Sand", "Sky", "Snow", "Terrain",
    "Vegetation", "Water", "Banner", "Bench", "Bike Rack", "Billboard", "Catch Basin", "CCTV Camera",
    "Fire Hydrant", "Junction Box", "Mailbox", "Manhole", "Phone Booth", "Pothole", "Street Light", "Pole",
    "Traffic Sign Frame", "Utility Pole", "Traffic Light", "Traffic Sign (Back)", "Traffic Sign (Front)",
    "Trash Can", "Bicycle", "Boat", "Bus", "Car", "Caravan", "Motorcycle", "On Rails", "Other Vehicle",
    "Trailer", "Truck", "Wheeled Slow", "Car Mount", "Ego Vehicle", "Unlabeled",
)


def test_cityscapes_names_all_known_and_things_map_to_themselves():
    lut, unknown = label_maps.build_lut(dict(enumerate(CITYSCAPES_19)))
    assert unknown == []
    for i, name in enumerate(CITYSCAPES_19):
        if name in THING_CLASSES or name in ("road", "sidewalk", "sky", "traffic light", "traffic sign"):
            assert LABELS[lut[i]] == name
    assert LABELS[lut[CITYSCAPES_19.index("rider")]] == "person"
    assert LABELS[lut[CITYSCAPES_19.index("vegetation")]] == "background"


def test_mapillary_v12_covers_every_class_and_the_paper_stuff_it_has():
    lut, unknown = label_maps.build_lut(dict(enumerate(MAPILLARY_V12)))
    assert unknown == []
    got = {MAPILLARY_V12[i]: LABELS[v] for i, v in enumerate(lut)}
    assert got["Lane Marking - Crosswalk"] == "crosswalk"
    assert got["Crosswalk - Plain"] == "crosswalk"
    assert got["Lane Marking - General"] == "lane marking"
    assert got["Service Lane"] == "service lane"
    assert got["Traffic Sign (Front)"] == "traffic sign"
    assert got["Bicyclist"] == "person"
    assert got["On Rails"] == "train"


def test_mapillary_v20_hierarchical_names_reach_every_stuff_class():
    names = {
        "construction--flat--road": "road",
        "construction--flat--service-lane": "service lane",
        "construction--flat--traffic-island": "traffic island",
        "construction--barrier--separator": "lane separator",
        "marking--discrete--crosswalk-zebra": "crosswalk",
        "marking--continuous--dashed": "lane marking",
        "marking--discrete--arrow--left": "lane marking",
        "object--traffic-light--general-upright": "traffic light",
        "object--traffic-sign--front": "traffic sign",
        "object--vehicle--car": "car",
        "human--rider--bicyclist": "person",
        "nature--sky": "sky",
    }
    for name, want in names.items():
        assert label_maps.canonical_label(name) == want, name
    assert set(STUFF_CLASSES) <= set(names.values())


def test_unknown_names_go_to_background_and_are_reported():
    lut, unknown = label_maps.build_lut({0: "road", 2: "Flying Saucer", 3: "CAR"})
    assert unknown == ["Flying Saucer"]
    assert lut.tolist() == [LABEL_INDEX["road"], LABEL_INDEX["background"], LABEL_INDEX["background"],
                            LABEL_INDEX["car"]]


def _two_region_map(h=60, w=80):
    labels = np.full((h, w), LABEL_INDEX["road"], np.uint8)
    labels[:, 40:] = LABEL_INDEX["sidewalk"]
    return labels


def test_boundary_noise_moves_boundaries_by_at_most_max_px():
    labels = _two_region_map()
    noisy = seg.boundary_noise(labels, 3.0, np.random.default_rng(0))
    changed = np.argwhere(noisy != labels)
    assert len(changed) > 0
    # only pixels within 3 px (+1 for nearest rounding) of the boundary at column 40 change
    assert np.abs(changed[:, 1] - 39.5).max() <= 4.5
    # deterministic in the generator, exact without noise
    np.testing.assert_array_equal(noisy, seg.boundary_noise(labels, 3.0, np.random.default_rng(0)))
    np.testing.assert_array_equal(seg.boundary_noise(labels, 0.0, np.random.default_rng(0)), labels)


def test_class_noise_relabels_whole_regions_to_their_confuser():
    labels = np.full((40, 40), LABEL_INDEX["road"], np.uint8)
    labels[5:10, 5:10] = LABEL_INDEX["lane marking"]
    labels[20:25, 20:25] = LABEL_INDEX["lane marking"]
    labels[30:35, 2:8] = LABEL_INDEX["background"]  # background has no confuser
    flipped = seg.class_noise(labels, 1.0, np.random.default_rng(0))
    assert not (flipped == LABEL_INDEX["lane marking"]).any()
    assert (flipped[30:35, 2:8] == LABEL_INDEX["background"]).all()
    # prob 0.5: each marking region flips entirely or not at all
    half = seg.class_noise(labels, 0.5, np.random.default_rng(3))
    for sl in (np.s_[5:10, 5:10], np.s_[20:25, 20:25]):
        assert len(np.unique(half[sl])) == 1
    np.testing.assert_array_equal(seg.class_noise(labels, 0.0, np.random.default_rng(0)), labels)


@pytest.fixture
def no_network(monkeypatch):
    """Fail any attempt to open a network connection; HF in offline mode."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args!r}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def tiny_segformer(path, names):
    import torch
    from transformers import SegformerConfig, SegformerForSemanticSegmentation, SegformerImageProcessor

    torch.manual_seed(0)
    cfg = SegformerConfig(num_channels=3, num_encoder_blocks=2, depths=[1, 1], sr_ratios=[2, 1],
                          hidden_sizes=[8, 16], patch_sizes=[7, 3], strides=[4, 2], num_attention_heads=[1, 1],
                          mlp_ratios=[2, 2], decoder_hidden_size=16, num_labels=len(names),
                          id2label=dict(enumerate(names)), label2id={n: i for i, n in enumerate(names)})
    model = SegformerForSemanticSegmentation(cfg)
    model.save_pretrained(path)
    SegformerImageProcessor(size={"height": 64, "width": 64}).save_pretrained(path)
    return model


def test_hf_segformer_loads_locally_and_maps_labels(tmp_path, no_network):
    import torch

    torch.set_num_threads(1)
    names = ["road", "Lane Marking - Crosswalk", "construction--flat--traffic-island", "rider", "car", "Flying Saucer"]
    tiny_segformer(tmp_path, names)
    backend = seg.HFSegmentation(str(tmp_path), size=(96, 54), batch_size=2)
    assert backend.unknown_classes == ["Flying Saucer"]
    rgb = np.random.default_rng(0).integers(0, 256, (3, 54, 96, 3), dtype=np.uint8)
    out = backend.predict(rgb, np.arange(3), np.arange(3))
    assert out.shape == (3, 54, 96) and out.dtype == np.uint8
    allowed = {LABEL_INDEX[n] for n in ("road", "crosswalk", "traffic island", "person", "car", "background")}
    assert set(np.unique(out).tolist()) <= allowed
    # same answer as running the model by hand and mapping its argmax through the table
    from transformers import SegformerForSemanticSegmentation, SegformerImageProcessor

    model = SegformerForSemanticSegmentation.from_pretrained(str(tmp_path), local_files_only=True).eval()
    proc = SegformerImageProcessor.from_pretrained(str(tmp_path), local_files_only=True)
    with torch.inference_mode():
        logits = model(**proc(images=list(rgb), return_tensors="pt")).logits
    ids = torch.nn.functional.interpolate(logits, size=(54, 96), mode="bilinear", align_corners=False).argmax(1)
    want = np.array([LABEL_INDEX[n] for n in ("road", "crosswalk", "traffic island", "person", "car",
                                               "background")], np.uint8)[ids.numpy()]
    np.testing.assert_array_equal(out, want)


def test_hf_without_model_dir_is_a_clear_error():
    with pytest.raises(ValueError, match="model_dir"):
        seg.HFSegmentation(None, size=(8, 8))
