"""Read-side API of SynthHDD ground truth (see schemas/synth.py).

SessionTruth loads one ``ground_truth/<session_id>/`` folder and answers per
frame: boxes of visible objects, dense maps (re-rendered from the stored
states through the same Scene that rendered the video, not stored) and 3D
agent states.  The `sim` perception backends read this.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd

from schemas import synth as SY
from stages.synth import world as W
from stages.synth.scene import Camera, Scene


class SynthTruthError(ValueError):
    """A ground-truth folder is missing files or holds something unexpected."""


class SessionTruth:
    """Ground truth of one session."""

    def __init__(self, scene: Scene, camera_json: dict, directory: str = ""):
        self.scene = scene
        self._camera = camera_json
        self.directory = directory

    @classmethod
    def load(cls, ground_truth_session_dir: str) -> "SessionTruth":
        d = ground_truth_session_dir
        need = (SY.CAMERA_FILE, SY.EGO_TABLE, SY.AGENTS_TABLE, SY.APPEARANCE_TABLE)
        missing = [n for n in need if not os.path.exists(os.path.join(d, n))]
        if missing:
            raise SynthTruthError(f"SynthHDD ground truth {d!r} lacks {missing}; was the release written "
                                  f"completely (look for {SY.SUCCESS_MARKER} at its root)?")
        with open(os.path.join(d, SY.CAMERA_FILE)) as fh:
            cj = json.load(fh)
        try:
            cam = Camera(K=np.asarray(cj[SY.CAMERA_K], float), width=int(cj[SY.CAMERA_WIDTH]),
                         height=int(cj[SY.CAMERA_HEIGHT]), camera_height_m=float(cj["camera_height_m"]),
                         pitch_rad=float(cj["pitch_rad"]), fps=float(cj["fps"]), hfov_deg=float(cj["hfov_deg"]),
                         cam_forward_m=float(cj["cam_forward_m"]))
            world = W.WorldSpec.from_json(cj["world"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SynthTruthError(f"{os.path.join(d, SY.CAMERA_FILE)}: bad or missing key: {exc}") from exc
        ego = pd.read_parquet(os.path.join(d, SY.EGO_TABLE))
        agents = pd.read_parquet(os.path.join(d, SY.AGENTS_TABLE))
        app = pd.read_parquet(os.path.join(d, SY.APPEARANCE_TABLE))
        scene = Scene(cam, world, int(cj.get("tile_seed", 0)), cj.get("lighting", "sunny"), ego, agents, app)
        return cls(scene, cj, d)

    @property
    def camera(self) -> dict:
        """K (3x3 at source size), width, height, camera_height_m, pitch_rad, fps (+ hfov_deg)."""
        c = self.scene.camera
        return {SY.CAMERA_K: c.K.copy(), SY.CAMERA_WIDTH: c.width, SY.CAMERA_HEIGHT: c.height,
                "camera_height_m": c.camera_height_m, "pitch_rad": c.pitch_rad, "fps": c.fps, "hfov_deg": c.hfov_deg}

    @property
    def n_frames(self) -> int:
        return self.scene.n_frames()

    def _check(self, frame: int) -> int:
        f = int(frame)
        if not 0 <= f < self.n_frames:
            raise SynthTruthError(f"{self.directory}: frame {frame} outside 0..{self.n_frames - 1}")
        return f

    def boxes(self, source_frame: int) -> pd.DataFrame:
        """Visible agents at a frame: schemas.synth.BOX_COLUMNS (boxes in source px, x/y/z the
        3D box centre in camera coords, depth_m = its z)."""
        return self.scene.boxes(self._check(source_frame))[list(SY.BOX_COLUMNS)]

    def render(self, source_frame: int, size: tuple[int, int]) -> dict:
        """semantic (H, W) uint8 labelspace index, depth (H, W) float32 m (sky SKY_DEPTH_M),
        instance (H, W) int32 (0 = none) at size (W, H)."""
        r = self.scene.render(self._check(source_frame), tuple(size), truth=True, colour=False)
        return {k: r[k] for k in (SY.SEMANTIC, SY.DEPTH, SY.INSTANCE)}

    def image(self, source_frame: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Noise-free colour frame (H, W, 3) uint8 BGR (the video adds photometric noise)."""
        return self.scene.render(self._check(source_frame), size)["image"]

    def agents(self, source_frame: int) -> pd.DataFrame:
        """3D agent states: AGENT_COLUMNS (world) plus cam_x, cam_y, cam_z of the box centre."""
        f = self._check(source_frame)
        rows = self.scene.agent_rows(f).copy()
        pose = self.scene.pose(f)
        pc = pose.to_cam(rows[[SY.COL_X, SY.COL_Y, SY.COL_Z]].to_numpy(float)) if len(rows) else np.zeros((0, 3))
        rows["cam_x"], rows["cam_y"], rows["cam_z"] = pc[:, 0], pc[:, 1], pc[:, 2]
        return rows.reset_index(drop=True)

    def ego(self, source_frame: int) -> dict:
        return self.scene.ego.loc[self._check(source_frame)].to_dict()
