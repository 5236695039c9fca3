"""Localize new images in a recorded scene: register each image against the scene's fragments and give the camera
pose in the scene's frame (the recording's world frame), with the registration decision. ``fsi2p localize``.

    from fsi2p.localize import Localizer
    loc = Localizer.from_scene("runs/kitchen")            # an ``fsi2p adapt`` folder: its model and fragments
    result = loc(image, K=None, depth=None)               # K: the scene's own when None
    result.registered, result.world_to_camera             # (4, 4) p_cam = R p_world + t, docs/conventions.md

A scene is an ``fsi2p adapt`` run folder (``model.safetensors`` + ``data/``) or any prepared dataset folder with a
model given; its fragments come from ``metadata/fragments.json`` with their ``cloud_to_world`` poses. Every
candidate fragment is registered (one model load, the clouds read once); the accepted result with the most inlier
matches wins, and ``world_to_camera = transform @ inverse(cloud_to_world)``. When no fragment is accepted there
is no pose: the result says why for the best candidate.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.api import Registrator
from fsi2p.errors import FsI2PError
from fsi2p.geometry.se3 import inverse

FRAGMENT_SPLITS = ("train", "val", "test", "all")


@dataclass
class Fragment:
    """One fragment of a scene: ``cloud`` (N, 3) metres in its own frame, ``cloud_to_world`` (4, 4)."""

    name: str  # the cloud file, relative to the dataset's data/
    split: str
    cloud_to_world: np.ndarray
    cloud_path: Path
    cloud: np.ndarray | None = field(default=None, repr=False)

    def points(self) -> np.ndarray:
        if self.cloud is None:
            from fsi2p.data.io import load_cloud_npy

            self.cloud = np.asarray(load_cloud_npy(self.cloud_path), dtype=np.float32)
        return self.cloud


@dataclass
class Localization:
    """The outcome for one image. world_to_camera / camera_to_world: (4, 4) when ``registered``, else None."""

    image: str
    registered: bool
    reason: str
    world_to_camera: np.ndarray | None
    fragment: str | None  # the fragment the pose came from (or the best rejected candidate)
    num_inliers: int
    score: float  # inlier ratio of that registration
    match_score: float
    candidates: int
    seconds: float

    @property
    def camera_to_world(self) -> np.ndarray | None:
        return None if self.world_to_camera is None else inverse(self.world_to_camera)

    def row(self) -> dict[str, Any]:
        """A flat record for CSV / JSON (pose as 16 row-major numbers, empty when not registered)."""
        pose = [] if self.world_to_camera is None else [float(v) for v in self.world_to_camera.ravel()]
        return {"image": self.image, "registered": self.registered, "reason": self.reason,
                "fragment": self.fragment, "num_inliers": self.num_inliers, "inlier_ratio": round(self.score, 4),
                "match_score": round(self.match_score, 4), "candidates": self.candidates,
                "seconds": round(self.seconds, 3), "world_to_camera": pose}


def read_fragments(dataset: str | os.PathLike, split: str = "train") -> list[Fragment]:
    """The fragments of a prepared dataset folder (``split``: train, val, test or all)."""
    from fsi2p.data.prepare import FRAGMENTS_FILE

    root = Path(dataset)
    path = root / "metadata" / FRAGMENTS_FILE
    if not path.is_file():
        raise FsI2PError(f"{root}: no metadata/{FRAGMENTS_FILE} (prepare it again with this version of "
                         "fsi2p prepare to record the fragments' poses)")
    if split not in FRAGMENT_SPLITS:
        raise FsI2PError(f"--fragments {split!r}: choose from {', '.join(FRAGMENT_SPLITS)}")
    records = json.loads(path.read_text())
    frags = [Fragment(name=r["cloud_file"], split=r["split"], cloud_to_world=np.asarray(r["cloud_to_world"]),
                      cloud_path=root / "data" / r["cloud_file"]) for r in records
             if split == "all" or r["split"] == split]
    if not frags:
        raise FsI2PError(f"{root}: no {split!r} fragments")
    return frags


def scene_intrinsics(dataset: str | os.PathLike, fragments: list[Fragment]) -> np.ndarray | None:
    """The K of the scene folder holding the fragments when they share one, else None."""
    from fsi2p.data.io import read_intrinsics

    scenes = {Path(f.name).parts[0] for f in fragments}
    if len(scenes) != 1:
        return None
    path = Path(dataset) / "data" / scenes.pop() / "camera-intrinsics.txt"
    return read_intrinsics(path) if path.is_file() else None


class Localizer:
    """A model and the fragments of one scene; call it on images."""

    def __init__(self, registrator: Registrator, fragments: list[Fragment], K: np.ndarray | None = None) -> None:
        self.registrator, self.fragments, self.K = registrator, fragments, K

    @classmethod
    def from_scene(cls, scene: str | os.PathLike, checkpoint: str | os.PathLike | None = None, *,
                   fragments: str = "train", device: str = "auto", **kwargs: Any) -> "Localizer":
        """``scene``: an ``fsi2p adapt`` folder (its ``model.safetensors`` unless ``checkpoint``) or a prepared
        dataset folder (then ``checkpoint`` is required)."""
        from fsi2p.engine.adapt import MODEL_FILE

        root = Path(scene)
        dataset = root / "data" if (root / "data" / "metadata").is_dir() else root
        if checkpoint is None:
            if not (root / MODEL_FILE).is_file():
                raise FsI2PError(f"--scene {root}: no {MODEL_FILE} (an fsi2p adapt folder has one); pass "
                                 "--checkpoint")
            checkpoint = root / MODEL_FILE
        frags = read_fragments(dataset, fragments)
        reg = Registrator.from_checkpoint(checkpoint, device=device, warn=False, **kwargs)
        return cls(reg, frags, scene_intrinsics(dataset, frags))

    def __call__(self, image: Any, K: Any = None, depth: Any = None, *, name: str = "", pnp: str = "poselib",
                 seed: int = 0, depth_scale: float | None = None, refine: bool = True) -> Localization:
        """Register ``image`` (H, W, 3) against every fragment; K (3, 3) of the image (None: the scene's); ``refine``
        as :meth:`fsi2p.api.Registrator.__call__`."""
        K = self.K if K is None else K
        if K is None:
            raise FsI2PError("the scene has no single camera-intrinsics.txt; give the image's K")
        start = time.perf_counter()
        best, best_frag = None, None
        for frag in self.fragments:
            res = self.registrator(image, frag.points(), K, depth, pnp=pnp, seed=seed, depth_scale=depth_scale,
                                 refine=refine)
            if best is None or (res.registered, res.num_inliers) > (best.registered, best.num_inliers):
                best, best_frag = res, frag
        assert best is not None and best_frag is not None
        pose = best.transform @ inverse(best_frag.cloud_to_world) if best.registered else None
        return Localization(image=name, registered=bool(best.registered), reason=best.reason, world_to_camera=pose,
                            fragment=best_frag.name, num_inliers=int(best.num_inliers), score=float(best.score),
                            match_score=float(best.match_score), candidates=len(self.fragments),
                            seconds=time.perf_counter() - start)
