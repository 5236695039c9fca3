"""The shipped checkpoints keep registering the fixed pairs they registered when they were shipped.

``fsi2p/assets/tum-desk.json`` lists them under ``regression``: test pairs of the TUM desk (``../shared/data``,
prepared here with the defaults, as its card's command does); ``demo.json`` lists seen-rooms test pairs (rendered
here, as ``fsi2p demo`` renders them). A change to the model code, the data path, the
preparation or PnP that breaks registration fails here, in CI, in about half a minute.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsi2p import api
from fsi2p.data.dataset import PairDataset
from fsi2p.data.prepare import prepare
from fsi2p.geometry import metrics as M

ASSETS = Path(api.__file__).resolve().parent / "assets"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _unregistered(weights: Path, ds: PairDataset, spec: dict) -> list[str]:
    """The card's regression pairs that ``weights`` no longer registers (RMSE >= 0.1 m), with their RMSE."""
    index = {(ds.entries[i]["image_file"], ds.entries[i]["cloud_file"]): i for i in range(len(ds))}
    registrator = api.Registrator.from_checkpoint(weights, device="cpu", warn=False)
    failed = []
    for image_file, cloud_file in spec["pairs"]:
        pair = ds[index[(image_file, cloud_file)]]
        res = registrator(pair.image, pair.cloud, pair.K, pair.depth, pnp=spec["pnp"], seed=spec["seed"])
        rmse = M.registration_rmse(res.transform, pair.transform, pair.cloud) if res.success else float("inf")
        if not rmse < M.RR_THRESHOLD:
            failed.append(f"{image_file} -> {cloud_file}: RMSE {rmse:.3f} m")
    return failed


def test_tum_desk_model_registers_its_regression_pairs(tmp_path):
    weights, card_file = ASSETS / "tum-desk.safetensors", ASSETS / "tum-desk.json"
    assert weights.is_file() and card_file.is_file(), "the real-data model is part of the install"
    spec = json.loads(card_file.read_text())["regression"]
    raw = SHARED / spec["data"]
    if not raw.is_dir():
        pytest.skip(f"{raw} not present (the shared real data sits beside the repository)")
    prepare("7scenes", raw, tmp_path / "tum", verbose=False, workers=2)
    failed = _unregistered(weights, PairDataset(tmp_path / "tum", spec["split"]), spec)
    assert not failed, "the shipped model no longer registers: " + "; ".join(failed)


def test_demo_model_registers_its_regression_pairs(tmp_path):
    """The demo model's card lists seen-rooms test pairs it registered when shipped (rendered here, no data needed)."""
    from fsi2p.demo import SEEN_ROOMS_PREPARE, render_seen_rooms_test

    weights, card_file = ASSETS / "demo.safetensors", ASSETS / "demo.json"
    card = json.loads(card_file.read_text())
    assert card["protocol"] == "seen-rooms", "the demo model is the seen-rooms model"
    spec = card["regression"]
    render_seen_rooms_test(tmp_path / "raw", rooms=spec["rooms"])
    prepare("7scenes", tmp_path / "raw", tmp_path / "prepared", verbose=False, workers=2, **SEEN_ROOMS_PREPARE)
    failed = _unregistered(weights, PairDataset(tmp_path / "prepared", spec["split"]), spec)
    assert not failed, "the shipped demo model no longer registers: " + "; ".join(failed)
