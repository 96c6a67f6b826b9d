"""Column names shared by many tables: the clip, session, split, frame, object and box columns.

Each artifact's schema module re-exports the ones its tables carry (``COL_SESSION =
CM.COL_SESSION``), so code addresses a column through the schema of the table it reads and
a shared name is spelled once.
"""
from __future__ import annotations

COL_SESSION = "session"            # session id (hdd_layout: YYYYMMDDhhmm; videos: the file stem)
COL_CLIP_ID = "clip_id"            # <session>_<first source frame, 6 digits>
COL_SPLIT = "split"                # train / val / test (clips) or train / val / test1 (windows)
COL_FRAME = "frame"                # a frame index; each table says whose (source or sampled)
COL_TIMESTAMP_MS = "timestamp_ms"  # ms from the session's first frame
COL_INSTANCE_ID = "instance_id"    # SynthHDD ground-truth object id
COL_TRACK_ID = "track_id"          # Deep SORT track id, unique within a clip
COL_CLASS = "class"                # labelspace.THING_CLASSES name
COL_X1 = "x1"
COL_Y1 = "y1"
COL_X2 = "x2"
COL_Y2 = "y2"
BOX = (COL_X1, COL_Y1, COL_X2, COL_Y2)  # pixel box corners; each table says in which image
