"""The shipped real-data checkpoint keeps registering the fixed pairs it registered when it was shipped.

``fsi2p/assets/tum-desk.json`` lists them under ``regression``: test pairs of the TUM desk (``../shared/data``,
prepared here with the defaults, as its card's command does). A change to the model code, the data path, the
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


def test_tum_desk_model_registers_its_regression_pairs(tmp_path):
    weights, card_file = ASSETS / "tum-desk.safetensors", ASSETS / "tum-desk.json"
    assert weights.is_file() and card_file.is_file(), "the real-data model is part of the install"
    spec = json.loads(card_file.read_text())["regression"]
    raw = SHARED / spec["data"]
    if not raw.is_dir():
        pytest.skip(f"{raw} not present (the shared real data sits beside the repository)")
    prepare("7scenes", raw, tmp_path / "tum", verbose=False, workers=2)
    ds = PairDataset(tmp_path / "tum", spec["split"])
    index = {(ds.entries[i]["image_file"], ds.entries[i]["cloud_file"]): i for i in range(len(ds))}
    registrator = api.Registrator.from_checkpoint(weights, device="cpu", warn=False)
    failed = []
    for image_file, cloud_file in spec["pairs"]:
        pair = ds[index[(image_file, cloud_file)]]
        res = registrator(pair.image, pair.cloud, pair.K, pair.depth, pnp=spec["pnp"], seed=spec["seed"])
        rmse = M.registration_rmse(res.transform, pair.transform, pair.cloud) if res.success else float("inf")
        if not rmse < M.RR_THRESHOLD:
            failed.append(f"{image_file} -> {cloud_file}: RMSE {rmse:.3f} m")
    assert not failed, "the shipped model no longer registers: " + "; ".join(failed)
