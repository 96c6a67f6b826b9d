"""Every column name, array name and layout, one module per artifact.

Code imports a schema module under one alias everywhere (ALIASES; tests/test_vocabulary.py
holds every import to it), so an alias always means the same module.
"""

ALIASES = {
    "common": "CM", "depth": "DP", "evaluation": "EV", "fidelity": "FI", "frames": "FR", "graphs": "GR", "hdd_layout": "HL", "labels": "LB",
    "labelspace": "LSP", "report": "RP", "scores": "SC", "scores_dictionary": "SD", "segmentation": "SG",
    "synth": "SY", "tracks": "TK", "train": "TR", "unproject": "UP", "video_labels": "VL",
}
