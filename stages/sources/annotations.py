"""HDD annotations: events tables, ELAN .eaf files, risk boxes, per-frame labels.

Design note.  Every annotation source is normalised into one *events frame*
(columns layer, label, start_ms, end_ms) for one session, where `layer` is
goal / stimulus / cause and `label` is a class name of schemas.hdd_layout
(goal -> INTENTION_CLASSES, stimulus -> "stop"/"deviate", cause ->
CAUSE_CLASSES).  Raw event ids go through the catalog's id maps; a value that
already is a class name is taken as is (SynthHDD writes names, a hand-made
table may too).  Ids the maps do not know (HDD has more layers) are ignored.

An event covers annotation frames int(start_ms * f / 1000) ..
int(end_ms * f / 1000) inclusive (f = event_fps, 30 for HDD: the public
loaders' ``int(ms * 0.03)``); a sampled frame at t ms sits on annotation frame
round(t * f / 1000).  Where events of one layer overlap, the later-starting one
wins (the more specific, shorter event is normally nested inside).

Loading is safe by default: XML is parsed with defusedxml when installed and
otherwise refused if it declares a DTD or entities; a pickled index is only
opened when the catalog sets ``trust_pickle: true``.
"""
from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
import pandas as pd

from schemas import common as CM
from schemas import hdd_layout as HL
from stages.sources.errors import AnnotationError
from stages.sources.meta import ReleaseClipMeta

STIMULUS_LABELS = ("stop", "deviate")
LAYERS = (HL.LAYER_GOAL, HL.LAYER_STIMULUS, HL.LAYER_CAUSE)
EVENTS_FRAME_COLUMNS = (HL.COL_LAYER, "label", HL.COL_START_MS, HL.COL_END_MS)
PICKLE_SUFFIXES = (".pkl", ".pickle")


def _norm_map(m: Mapping | None, default: Mapping) -> dict[int, str]:
    return {int(k): str(v) for k, v in (m if m is not None else default).items()}


def event_maps(goal=None, cause=None, stimulus=None) -> dict[str, dict[int, str]]:
    """layer -> {event id -> label} with hdd_layout defaults; JSON keys may be strings.

    Every label must be a class of its layer (a typo in a catalog map is an
    error here, not a crash mid-run).
    """
    maps = {HL.LAYER_GOAL: _norm_map(goal, HL.DEFAULT_GOAL_EVENTS),
            HL.LAYER_CAUSE: _norm_map(cause, HL.DEFAULT_CAUSE_EVENTS),
            HL.LAYER_STIMULUS: _norm_map(stimulus, HL.DEFAULT_STIMULUS_EVENTS)}
    for layer, m in maps.items():
        bad = {k: v for k, v in m.items() if v not in _known_names(layer)}
        if bad:
            raise AnnotationError(f"{layer}_events: unknown labels {bad}; expected one of {_known_names(layer)}")
    return maps


def _known_names(layer: str) -> tuple[str, ...]:
    return {HL.LAYER_GOAL: HL.INTENTION_CLASSES, HL.LAYER_STIMULUS: STIMULUS_LABELS,
            HL.LAYER_CAUSE: HL.CAUSE_CLASSES}[layer]


def _layer_of(text: str) -> str | None:
    t = str(text).strip().lower()
    for layer in LAYERS:
        if layer in t:
            return layer
    if "operation" in t or "tactical" in t:
        return HL.LAYER_GOAL
    return None


def map_event(layer: Any, value: Any, maps: Mapping[str, Mapping[int, str]]) -> tuple[str, str] | None:
    """(layer, label) for one raw event, or None when it is not a labelled event."""
    lay = _layer_of(layer) if layer is not None and str(layer) not in ("", "nan", "None") else None
    text = str(value).strip()
    try:
        ident = int(float(text))
    except ValueError:
        ident = None
    if ident is not None:
        for cand in ([lay] if lay else LAYERS):
            if ident in maps[cand]:
                return cand, maps[cand][ident]
        return None
    name = text.lower()
    for cand in ([lay] if lay else LAYERS):
        if name in _known_names(cand):
            return cand, name
    return None


def _read_table(path: str, trust_pickle: bool, key: str) -> pd.DataFrame:
    if not os.path.isfile(path):
        raise AnnotationError(f"{key} file not found: {path}")
    low = path.lower()
    try:
        if low.endswith(".parquet") or low.endswith(".pq"):
            return pd.read_parquet(path)
        if low.endswith(PICKLE_SUFFIXES):
            if not trust_pickle:
                raise AnnotationError(f"{path}: refusing to unpickle {key} (a pickle can run code); "
                                      f"set `trust_pickle: true` in the catalog if you trust this file")
            import pickle

            with open(path, "rb") as fh:
                obj = pickle.load(fh)  # opted in by trust_pickle
            return obj if isinstance(obj, pd.DataFrame) else pd.DataFrame(obj)
        return pd.read_csv(path)
    except AnnotationError:
        raise
    except Exception as exc:  # readers raise many types for a bad file
        raise AnnotationError(f"{path}: cannot read {key} table ({type(exc).__name__}: {exc})") from exc


def session_key(value: Any) -> str:
    """Session ids compare as strings; floats from CSV ('2017...0.0') are normalised."""
    text = str(value).strip()
    if text.endswith(".0") and text[:-2].isdigit():
        text = text[:-2]
    return text


def events_from_table(path: str, session: str, maps, trust_pickle: bool = False) -> pd.DataFrame:
    table = _read_table(path, trust_pickle, "events")
    need = (HL.COL_SESSION_ID, HL.COL_EVENT_TYPE, HL.COL_START_MS, HL.COL_END_MS)
    missing = [c for c in need if c not in table.columns]
    if missing:
        raise AnnotationError(f"{path}: events table lacks columns {missing}; expected {list(HL.EVENT_COLUMNS)}")
    rows = table[table[HL.COL_SESSION_ID].map(session_key) == session]
    out = []
    for layer, etype, s, e in zip(rows[HL.COL_LAYER] if HL.COL_LAYER in rows else [None] * len(rows),
                                  rows[HL.COL_EVENT_TYPE], rows[HL.COL_START_MS], rows[HL.COL_END_MS]):
        mapped = map_event(layer, etype, maps)
        if mapped is None or pd.isna(s) or pd.isna(e):
            continue
        out.append((mapped[0], mapped[1], float(s), float(e)))
    return pd.DataFrame(out, columns=list(EVENTS_FRAME_COLUMNS))


def _parse_xml(data: bytes, path: str):
    try:
        import defusedxml.ElementTree as safe_et  # type: ignore

        return safe_et.fromstring(data)
    except ImportError:
        pass
    head = data.upper()
    if b"<!DOCTYPE" in head or b"<!ENTITY" in head:
        raise AnnotationError(f"{path}: EAF declares a DTD/entities, which this parser refuses "
                              f"(install defusedxml to parse such files safely)")
    import xml.etree.ElementTree as ET

    return ET.fromstring(data)


def events_from_eaf(path: str, maps) -> pd.DataFrame:
    """Events of one ELAN file: tiers named like a layer, annotation values = ids or names."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise AnnotationError(f"{path}: cannot read EAF ({exc})") from exc
    try:
        root = _parse_xml(data, path)
    except AnnotationError:
        raise
    except Exception as exc:  # ParseError and defusedxml's errors
        raise AnnotationError(f"{path}: not valid EAF XML ({exc})") from exc
    slots = {}
    for slot in root.iter("TIME_SLOT"):
        if slot.get("TIME_VALUE") is not None:
            slots[slot.get("TIME_SLOT_ID")] = float(slot.get("TIME_VALUE"))
    out = []
    for tier in root.iter("TIER"):
        layer = _layer_of(tier.get("TIER_ID", "")) or _layer_of(tier.get("LINGUISTIC_TYPE_REF", ""))
        if layer is None:
            continue
        for ann in tier.iter("ALIGNABLE_ANNOTATION"):
            s, e = slots.get(ann.get("TIME_SLOT_REF1")), slots.get(ann.get("TIME_SLOT_REF2"))
            value = (ann.findtext("ANNOTATION_VALUE") or "").strip()
            if s is None or e is None or not value:
                continue
            mapped = map_event(layer, value, maps)
            if mapped is not None:
                out.append((mapped[0], mapped[1], s, e))
    return pd.DataFrame(out, columns=list(EVENTS_FRAME_COLUMNS))


def session_events(meta: ReleaseClipMeta) -> pd.DataFrame:
    """All events of the clip's session from the annotation files named in its meta."""
    maps = meta.event_maps()  # validated by event_maps when the source listed the clip
    parts = []
    if meta.events:
        parts.append(events_from_table(meta.events, meta.session, maps, meta.trust_pickle))
    if meta.eaf:
        parts.append(events_from_eaf(meta.eaf, maps))
    if not parts:
        return pd.DataFrame(columns=list(EVENTS_FRAME_COLUMNS))
    return pd.concat(parts, ignore_index=True).drop_duplicates()


def frame_labels(events: pd.DataFrame, timestamps_ms: np.ndarray, event_fps: float):
    """Per sampled frame: (intention int8 (F,), response_raw str (F,), cause str (F,)).

    timestamps_ms: (F,) ms from the session's first frame.
    """
    ts = np.asarray(timestamps_ms, dtype=np.float64)
    ann_frame = np.round(ts * event_fps / 1000.0).astype(np.int64)
    intention = np.zeros(len(ts), dtype=np.int8)
    response = np.array(["go"] * len(ts), dtype=object)
    cause = np.array(["none"] * len(ts), dtype=object)
    for layer, target in ((HL.LAYER_GOAL, intention), (HL.LAYER_STIMULUS, response), (HL.LAYER_CAUSE, cause)):
        ev = events[events[HL.COL_LAYER] == layer].sort_values(HL.COL_START_MS, kind="stable")
        for label, s, e in zip(ev["label"], ev[HL.COL_START_MS], ev[HL.COL_END_MS]):
            f0 = int(float(s) * event_fps / 1000.0 + 1e-6)
            f1 = int(float(e) * event_fps / 1000.0 + 1e-6)
            hit = (ann_frame >= f0) & (ann_frame <= f1)
            if layer == HL.LAYER_GOAL:
                target[hit] = HL.INTENTION_CLASSES.index(label)
            else:
                target[hit] = label
    return intention, response, cause


def stimulus_event_ids(events: pd.DataFrame, timestamps_ms: np.ndarray, event_fps: float) -> np.ndarray:
    """(F,) int64 per sampled frame: the Stop/Deviate event covering it, named by its start
    (ms, rounded) -- unique within a session and the same in every clip; -1 outside events.

    Coverage and overlap follow `frame_labels` exactly (the later-starting event wins), so a
    frame has an event id exactly when its response is Stop.
    """
    ts = np.asarray(timestamps_ms, dtype=np.float64)
    ann_frame = np.round(ts * event_fps / 1000.0).astype(np.int64)
    out = np.full(len(ts), -1, dtype=np.int64)
    ev = events[events[HL.COL_LAYER] == HL.LAYER_STIMULUS].sort_values(HL.COL_START_MS, kind="stable")
    for s, e in zip(ev[HL.COL_START_MS], ev[HL.COL_END_MS]):
        f0 = int(float(s) * event_fps / 1000.0 + 1e-6)
        f1 = int(float(e) * event_fps / 1000.0 + 1e-6)
        out[(ann_frame >= f0) & (ann_frame <= f1)] = int(round(float(s)))
    return out


def risk_boxes_for(path: str | None, session: str, trust_pickle: bool = False) -> pd.DataFrame:
    """Risk-object boxes of one session: frame, x1, y1, x2, y2, cause, track_id."""
    cols = [CM.COL_FRAME, *CM.BOX, HL.COL_CAUSE, CM.COL_TRACK_ID]
    if not path:
        return pd.DataFrame(columns=cols)
    table = _read_table(path, trust_pickle, "risk_boxes")
    missing = [c for c in (HL.COL_SESSION_ID, CM.COL_FRAME, *CM.BOX) if c not in table.columns]
    if missing:
        raise AnnotationError(f"{path}: risk-box table lacks columns {missing}; "
                              f"expected {list(HL.RISK_BOX_COLUMNS)}")
    rows = table[table[HL.COL_SESSION_ID].map(session_key) == session].copy()
    if HL.COL_CAUSE not in rows:
        rows[HL.COL_CAUSE] = ""
    if CM.COL_TRACK_ID not in rows:
        rows[CM.COL_TRACK_ID] = -1
    rows[CM.COL_TRACK_ID] = pd.to_numeric(rows[CM.COL_TRACK_ID], errors="coerce").fillna(-1).astype(np.int64)
    return rows[cols].sort_values(CM.COL_FRAME, kind="stable").reset_index(drop=True)


def nearest_boxes(boxes: pd.DataFrame, source_frames: np.ndarray, tolerance: int):
    """(F, 4) float32 box (NaN where none) and (F,) int64 track id of the nearest labelled frame.

    A box applies to a sampled frame when its frame is within `tolerance`
    source frames (half a sample period: the box belongs to that sample).
    """
    f = np.asarray(source_frames, dtype=np.int64)
    out = np.full((len(f), 4), np.nan, dtype=np.float32)
    tid = np.full(len(f), -1, dtype=np.int64)
    if len(boxes) == 0 or len(f) == 0:
        return out, tid
    bf = boxes[CM.COL_FRAME].to_numpy(np.int64)
    right = np.clip(np.searchsorted(bf, f), 0, len(bf) - 1)
    left = np.clip(right - 1, 0, len(bf) - 1)
    pick = np.where(np.abs(bf[right] - f) < np.abs(bf[left] - f), right, left)
    ok = np.abs(bf[pick] - f) <= tolerance
    xy = boxes[list(CM.BOX)].to_numpy(np.float32)
    out[ok] = xy[pick[ok]]
    tid[ok] = boxes[CM.COL_TRACK_ID].to_numpy(np.int64)[pick[ok]]
    return out, tid
