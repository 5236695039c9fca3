"""``fsi2p register`` on bad input: exit code 2, ONE stderr line ``error: ...`` naming the problem, no traceback,
no output folder left behind. Each case is a real file (or argument) run through ``fsi2p.cli.main``.

Not errors (tested at the end): a grey image for an RGB model and a colour image for a grayscale model (the loader
expands grey to RGB, the collate converts RGB to grey); a depth map given as a 3-channel image IS an error.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import stat
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from fsi2p import api, cli
from fsi2p.config import config_to_dict
from fsi2p.engine.checkpoint import CONFIG_KEY, WEIGHTS_FORMAT, save_weights
from fsi2p.models.model import build_model
from test_api import make_checkpoint, toy_config, write_inputs
from test_clouds import write_pcd, write_ply
from toy import toy_pair

_PATCHES: list[pytest.MonkeyPatch] = []  # patches a case builder made, undone after each test


@pytest.fixture(autouse=True)
def _undo_case_patches():
    yield
    while _PATCHES:
        _PATCHES.pop().undo()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    files = write_inputs(root / "in", toy_pair())
    files["ckpt"] = make_checkpoint(root / "toy.safetensors")
    return files


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse errors (e.g. --pnp choices) exit through _Parser.error
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def argv_for(base: dict[str, Path], out: Path, over: dict[str, object]) -> list[str]:
    opts: dict[str, object] = {"--image": base["image"], "--cloud": base["cloud"], "--intrinsics": base["K"],
                               "--checkpoint": base["ckpt"], "--out": out, "--device": "cpu"}
    opts.update(over)
    argv = ["register"]
    for k, v in opts.items():
        if v is not None:
            argv += [k, str(v)]
    return argv


# --------------------------------------------------------------------------------------------------------------------
# Case builders: (tmp folder, base files) -> argument overrides (None removes an argument)


def _write(path: Path, data: bytes | str) -> Path:
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def _png(tmp: Path, rgb: np.ndarray) -> Path:
    from fsi2p.data.io import write_image

    write_image(tmp / "small.png", rgb)
    return tmp / "small.png"


def _cloud_npy(tmp: Path, cloud: np.ndarray) -> Path:
    np.save(tmp / "c.npy", cloud)
    return tmp / "c.npy"


def _toy_cloud() -> np.ndarray:
    return toy_pair().cloud.copy()


def _tiny_cloud() -> np.ndarray:
    """20 points within 1 cm, inside one cell of every grid (0.1 / 0.2 / 0.4 m): enough points, no pyramid."""
    return (0.2 + np.random.default_rng(0).uniform(0, 0.01, (20, 3))).astype(np.float32)


def _with_rows(value: float, rows: int) -> Callable[[Path, dict], dict]:
    def build(tmp: Path, base: dict) -> dict:
        c = _toy_cloud()
        c[10: 10 + rows, 1] = value
        return {"--cloud": _cloud_npy(tmp, c)}
    return build


def _depth_png(tmp: Path, raw: np.ndarray) -> Path:
    cv2.imwrite(str(tmp / "d.png"), raw)
    return tmp / "d.png"


def _ckpt_wrong_shapes(tmp: Path, base: dict) -> dict:
    cfg = toy_config()
    other = toy_config()
    other.model.transformer.d_model = 64  # weights of a wider model stored with the toy config
    return {"--checkpoint": save_weights(tmp / "w.safetensors", build_model(other.model), cfg)}


def _ckpt_unknown_key(tmp: Path, base: dict) -> dict:
    cfg = toy_config()
    d = config_to_dict(cfg)
    d["data"]["voxel_sise"] = 0.05
    state = {k: v.contiguous() for k, v in build_model(cfg.model).state_dict().items()}
    save_file(state, str(tmp / "k.safetensors"), metadata={"format": WEIGHTS_FORMAT, CONFIG_KEY: json.dumps(d)})
    return {"--checkpoint": tmp / "k.safetensors"}


def _ckpt_no_limits(tmp: Path, base: dict) -> dict:
    return {"--checkpoint": make_checkpoint(tmp / "n.safetensors", limits=False)}


def _no_checkpoint(tmp: Path, base: dict) -> dict:
    # an install without the shipped checkpoint (the case builders run inside the test, so patching here holds
    # for this test's CLI call only; monkeypatch is not available to builders)
    patch = pytest.MonkeyPatch()
    patch.setattr(api, "REGISTER_CHECKPOINT", tmp / "not-installed" / "tum-desk.safetensors")
    _PATCHES.append(patch)
    return {"--checkpoint": None}


def _out_is_file(tmp: Path, base: dict) -> dict:
    return {"--out": _write(tmp / "out-file", "user data")}


def _out_not_writable(tmp: Path, base: dict) -> dict:
    ro = tmp / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    if os.access(ro, os.W_OK):
        ro.chmod(0o755)
        pytest.skip("running as root: a read-only folder is still writable")
    return {"--out": ro / "sub" / "reg"}


def _out_in_proc(tmp: Path, base: dict) -> dict:
    """Even root cannot make folders in /proc: the write itself fails (after the model ran) and is reported."""
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc")
    return {"--out": Path(f"/proc/fsi2p-test-{os.getpid()}/reg")}


def _cuda_missing(tmp: Path, base: dict) -> dict:
    if torch.cuda.is_available():
        pytest.skip("CUDA is available")
    return {"--device": "cuda"}


def _pose(values: np.ndarray) -> Callable[[Path, dict], dict]:
    def build(tmp: Path, base: dict) -> dict:
        np.savetxt(tmp / "T.txt", values)
        return {"--gt-pose": tmp / "T.txt"}
    return build


_NAN_POSE = np.eye(4)
_NAN_POSE[0, 3] = np.nan
_SHEAR_POSE = np.eye(4)
_SHEAR_POSE[0, 1] = 0.5

# (id, builder, regex the single error line must match)
CASES: list[tuple[str, Callable[[Path, dict], dict], str]] = [
    ("missing image", lambda t, b: {"--image": t / "nope.png"}, r"nope\.png: file not found"),
    ("garbage image", lambda t, b: {"--image": _write(t / "g.png", os.urandom(500))}, r"g\.png: not a readable image"),
    ("zero-byte image", lambda t, b: {"--image": _write(t / "z.png", b"")}, r"z\.png: not a readable image"),
    ("image smaller than the patch grid", lambda t, b: {"--image": _png(t, np.zeros((3, 4, 3), np.uint8))},
     r"image is 4x3 px, smaller than the model's 16x12 patch grid"),
    ("one-pixel-high image", lambda t, b: {"--image": _png(t, np.zeros((1, 128, 3), np.uint8))},
     r"image is 128x1 px, smaller than the model's 16x12 patch grid"),
    ("missing cloud", lambda t, b: {"--cloud": t / "nope.ply"}, r"nope\.ply: file not found"),
    ("empty cloud", lambda t, b: {"--cloud": _cloud_npy(t, np.zeros((0, 3), np.float32))}, r"c\.npy: the cloud has no"),
    ("cloud with NaN", _with_rows(np.nan, 5), r"c\.npy: 5 of 2944 points have NaN or inf"),
    ("cloud with inf", _with_rows(np.inf, 2), r"c\.npy: 2 of 2944 points have NaN or inf"),
    ("ply without vertices", lambda t, b: {"--cloud": write_ply(t / "e.ply", np.zeros((0, 3), np.float32))},
     r"e\.ply: PLY has no vertices"),
    ("pcd binary_compressed", lambda t, b: {"--cloud": write_pcd(t / "c.pcd", _toy_cloud()[:10],
                                                                 "binary_compressed")},
     r"binary_compressed' is not supported"),
    ("unknown cloud extension", lambda t, b: {"--cloud": _write(t / "c.las", b"LASF")},
     r"unknown cloud format '\.las'"),
    ("text cloud with 2 columns", lambda t, b: {"--cloud": _write(t / "c.xyz", "1 2 3\n4 5\n")},
     r"each line needs at least 3 numbers"),
    ("too few points", lambda t, b: {"--cloud": _cloud_npy(t, _toy_cloud()[:3])},
     r"c\.npy: 3 points; registration needs at least 16"),
    ("cloud inside one coarse voxel", lambda t, b: {"--cloud": _cloud_npy(t, _tiny_cloud())},
     r"only 1 node\(s\) left at the coarsest of 4 stages \(voxel 0\.4 m\) of 20 points"),
    ("missing K", lambda t, b: {"--intrinsics": t / "K.txt"}, r"K\.txt: file not found"),
    ("K with NaN", lambda t, b: {"--intrinsics": _write(t / "K.txt", "500 0 nan\n0 500 240\n0 0 1\n")},
     r"K\.txt: contains NaN or inf"),
    ("singular K", lambda t, b: {"--intrinsics": _write(t / "K.txt", "0 0 0\n0 0 0\n0 0 1\n")},
     r"K\.txt is singular"),
    ("non-3x3 K", lambda t, b: {"--intrinsics": _write(t / "K.txt", "500 0 320\n0 500 240\n")},
     r"K\.txt: expected 3x3 numbers, found 6"),
    ("K JSON without fx", lambda t, b: {"--intrinsics": _write(t / "K.json", '{"fy": 500, "cx": 64, "cy": 48}')},
     r"K\.json: intrinsics JSON needs fx, fy, cx, cy"),
    ("depth as a 3-channel image", lambda t, b: {"--depth": _depth_png(t, np.full((96, 128, 3), 1000, np.uint16))},
     r"d\.png: depth must be a single-channel"),
    ("depth of another size", lambda t, b: {"--depth": _depth_png(t, np.full((48, 64), 1000, np.uint16))},
     r"d\.png is 64x48 \(WxH\) but the image is 128x96"),
    ("all-invalid depth", lambda t, b: {"--depth": _depth_png(t, np.zeros((96, 128), np.uint16))},
     r"d\.png has no valid pixel"),
    ("bad --depth-scale", lambda t, b: {"--depth": b["depth"], "--depth-scale": -1}, r"--depth-scale must be > 0"),
    ("weights of another model", _ckpt_wrong_shapes, r"w\.safetensors: weights do not fit this model"),
    ("corrupt checkpoint", lambda t, b: {"--checkpoint": _write(t / "r.safetensors", os.urandom(4096))},
     r"r\.safetensors: not a safetensors file"),
    ("unknown config key", _ckpt_unknown_key, r"unknown config key 'data\.voxel_sise' \(did you mean"),
    ("checkpoint without neighbour limits", _ckpt_no_limits, r"no data\.neighbor_limits"),
    ("missing checkpoint", lambda t, b: {"--checkpoint": t / "none.safetensors"}, r"checkpoint not found"),
    ("no checkpoint and none shipped", _no_checkpoint, r"no checkpoint given and no shipped checkpoint found"),
    ("unknown --pnp", lambda t, b: {"--pnp": "ransac"}, r"argument --pnp: invalid choice: 'ransac'"),
    ("unknown --device", lambda t, b: {"--device": "tpu"}, r"--device 'tpu': not a torch device"),
    ("--device cuda without CUDA", _cuda_missing, r"CUDA is not available"),
    ("--gt-pose with NaN", _pose(_NAN_POSE), r"T\.txt: contains NaN or inf"),
    ("--gt-pose not rigid", _pose(_SHEAR_POSE), r"T\.txt: not a rigid 4x4 transform"),
    ("--out is a file", _out_is_file, r"out-file: exists and is not a folder"),
    ("--out not writable", _out_not_writable, r"is not writable"),
    ("--out below a file", lambda t, b: {"--out": _write(t / "afile", "user data") / "reg"},
     r"afile is not a folder"),
    ("--out cannot be created", _out_in_proc, r"fsi2p-test-.*: cannot write \(No such file or directory\)"),
]


@pytest.mark.parametrize("build,pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(build, pattern, base, tmp_path, capsys):
    case = tmp_path / "case"
    case.mkdir()
    out = tmp_path / "results" / "reg"
    over = build(case, base)
    code, stdout, stderr = run_cli(argv_for(base, out, over), capsys)
    lines = stderr.splitlines()
    assert code == 2, (stdout, stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    assert re.search(pattern, lines[0]), lines[0]
    assert not (tmp_path / "results").exists()  # no output folder (nor its parent) left behind
    for value in over.values():  # files the case made as the user's stay as they were
        if isinstance(value, Path) and value.name in ("out-file", "afile"):
            assert value.read_text() == "user data"
    target = Path(str(over.get("--out", out)))
    assert not target.exists() or target.is_file()
    assert not [p for p in case.rglob(".*tmp*")]


def test_at_least_twenty_kinds():
    assert len(CASES) >= 20


def test_pickle_named_safetensors_is_refused_without_running_it(base, tmp_path, capsys):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.mkdir, (str(marker),))

    plain = tmp_path / "plain.safetensors"
    plain.write_bytes(pickle.dumps({"weights": Evil()}))
    zipped = tmp_path / "torch.safetensors"
    torch.save({"weights": Evil()}, zipped)  # what torch.save(model.state_dict()) files look like
    for path in (plain, zipped):
        code, _, stderr = run_cli(argv_for(base, tmp_path / "out", {"--checkpoint": path}), capsys)
        assert code == 2 and stderr.startswith(f"error: {path}: not a safetensors file"), stderr
        assert len(stderr.splitlines()) == 1
    assert not marker.exists()
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------------------------------
# Accepted on purpose


def test_grey_image_for_an_rgb_model_and_colour_image_for_a_grey_model(base, tmp_path, capsys):
    rgb_ckpt = make_checkpoint(tmp_path / "rgb.safetensors", grayscale=False)
    grey = toy_pair().image[:, :, 0]
    cv2.imwrite(str(tmp_path / "grey.png"), grey)  # a 1-channel PNG
    colour = toy_pair().image.copy()
    colour[:, :, 0] //= 2  # really three different channels
    cv2.imwrite(str(tmp_path / "colour.png"), colour)
    for image, ckpt in ((tmp_path / "grey.png", rgb_ckpt), (tmp_path / "colour.png", base["ckpt"])):
        out = tmp_path / f"out-{image.stem}"
        code, stdout, stderr = run_cli(argv_for(base, out, {"--image": image, "--checkpoint": ckpt}), capsys)
        assert code in (0, 3), stderr  # 3 = ran, but the random-weight model's pose is not registered
        assert "error" not in stderr and "inliers:" in stdout
        assert (out / "result.json").is_file()
