"""Cloud readers (``fsi2p.data.clouds``): every format and variant against the array that was written."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from fsi2p.data.clouds import check_cloud, read_cloud
from fsi2p.errors import FsI2PError

RNG = np.random.default_rng(0)
XYZ = RNG.uniform(-3, 3, (37, 3)).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------------
# Writers (test-only, written from the format specs)


def write_ply(path: Path, xyz: np.ndarray, fmt: str = "binary_little_endian", xyz_type: str = "float",
              extra_before: bool = False, faces: bool = True) -> Path:
    """x y z of ``xyz_type``, then nx (float) and red (uchar); optionally an element before and faces after."""
    n = len(xyz)
    head = ["ply", f"format {fmt} 1.0", "comment written by test_clouds"]
    if extra_before:
        head += ["element camera 2", "property float fov", "property uchar id"]
    head += [f"element vertex {n}", f"property {xyz_type} x", f"property {xyz_type} y", f"property {xyz_type} z",
             "property float nx", "property uchar red"]
    if faces:
        head += ["element face 2", "property list uchar int vertex_indices"]
    head.append("end_header")
    body = b""
    if fmt == "ascii":
        lines = []
        if extra_before:
            lines += ["1.5 3", "0.7 4"]
        lines += [f"{x!r} {y!r} {z!r} 0.5 200" for x, y, z in xyz.astype(np.float64).tolist()]
        if faces:
            lines += ["3 0 1 2", "4 0 1 2 3"]
        body = ("\n".join(lines) + "\n").encode()
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        c = "f" if xyz_type == "float" else "d"
        if extra_before:
            body += struct.pack(f"{e}fB", 1.5, 3) + struct.pack(f"{e}fB", 0.7, 4)
        for x, y, z in xyz.tolist():
            body += struct.pack(f"{e}{c}{c}{c}fB", x, y, z, 0.5, 200)
        if faces:
            body += struct.pack(f"{e}B3i", 3, 0, 1, 2) + struct.pack(f"{e}B4i", 4, 0, 1, 2, 3)
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


def write_pcd(path: Path, xyz: np.ndarray, data: str = "binary") -> Path:
    """FIELDS x y z rgb normal(count 3): checks field offsets and counts."""
    n = len(xyz)
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS x y z rgb normal",
            "SIZE 4 4 4 4 4", "TYPE F F F U F", "COUNT 1 1 1 1 3", f"WIDTH {n}", "HEIGHT 1",
            "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {data}"]
    if data == "ascii":
        body = "".join(f"{x!r} {y!r} {z!r} 4278190080 0.1 0.2 0.3\n" for x, y, z in xyz.astype(np.float64).tolist())
        path.write_text("\n".join(head) + "\n" + body)
    else:
        dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("normal", "<f4", (3,))])
        table = np.zeros(n, dtype=dtype)
        table["x"], table["y"], table["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        table["rgb"] = 0xFF00FF
        table["normal"] = [0.0, 0.0, 1.0]
        payload = table.tobytes() if data == "binary" else struct.pack("<II", 10, 10) + b"\x00" * 10
        path.write_bytes(("\n".join(head) + "\n").encode() + payload)
    return path


# --------------------------------------------------------------------------------------------------------------------
# Formats


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("xyz_type", ["float", "double"])
def test_ply_variants(tmp_path, fmt, xyz_type):
    for before in (False, True):
        p = write_ply(tmp_path / f"c{before}.ply", XYZ, fmt, xyz_type, extra_before=before)
        got = read_cloud(p)
        assert got.dtype == np.float32 and got.shape == XYZ.shape
        np.testing.assert_array_equal(got, XYZ)  # float32 values survive float / double / repr text exactly


def test_ply_without_vertices_and_broken_files(tmp_path):
    p = tmp_path / "zero.ply"
    write_ply(p, XYZ[:0], "binary_little_endian", faces=True)
    with pytest.raises(FsI2PError, match="PLY has no vertices"):
        read_cloud(p)
    faces_only = tmp_path / "faces.ply"
    faces_only.write_text("ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
                          "end_header\n3 0 1 2\n")
    with pytest.raises(FsI2PError, match="PLY has no vertices"):
        read_cloud(faces_only)
    full = write_ply(tmp_path / "full.ply", XYZ, "binary_little_endian", faces=False).read_bytes()
    (tmp_path / "cut.ply").write_bytes(full[:-20])
    with pytest.raises(FsI2PError, match="truncated"):
        read_cloud(tmp_path / "cut.ply")
    (tmp_path / "eof.ply").write_bytes(b"ply\r\nformat ascii 1.0\r\nelement vertex 0\r\nend_header")
    with pytest.raises(FsI2PError, match="PLY has no vertices"):
        read_cloud(tmp_path / "eof.ply")
    (tmp_path / "nohead.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n")
    with pytest.raises(FsI2PError, match="end_header"):
        read_cloud(tmp_path / "nohead.ply")
    (tmp_path / "noz.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                      "property float y\nend_header\n1 2\n")
    with pytest.raises(FsI2PError, match="lacks z"):
        read_cloud(tmp_path / "noz.ply")


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd(tmp_path, data):
    got = read_cloud(write_pcd(tmp_path / "c.pcd", XYZ, data))
    np.testing.assert_array_equal(got, XYZ)


def test_pcd_binary_compressed_is_refused(tmp_path):
    p = write_pcd(tmp_path / "c.pcd", XYZ, "binary_compressed")
    with pytest.raises(FsI2PError, match="binary_compressed.*not supported"):
        read_cloud(p)


def test_npy_and_text(tmp_path):
    np.save(tmp_path / "c.npy", np.column_stack([XYZ, np.ones(len(XYZ))]).astype(np.float64))
    np.testing.assert_array_equal(read_cloud(tmp_path / "c.npy"), XYZ)
    rows = [f"{x!r} {y!r} {z!r} 255 0 0" for x, y, z in XYZ.astype(np.float64).tolist()]
    (tmp_path / "c.xyz").write_text("# a comment\n" + "\n".join(rows) + "\n\n")
    np.testing.assert_array_equal(read_cloud(tmp_path / "c.xyz"), XYZ)
    csv = [r.replace(" ", ",") for r in rows]
    (tmp_path / "c.txt").write_text("x,y,z,r,g,b\n" + "\n".join(csv))  # a header line, commas
    np.testing.assert_array_equal(read_cloud(tmp_path / "c.txt"), XYZ)
    (tmp_path / "tab.csv").write_text("\n".join("\t".join(r.split()[:3]) for r in rows))
    np.testing.assert_array_equal(read_cloud(tmp_path / "tab.csv"), XYZ)
    (tmp_path / "short.xyz").write_text("1 2 3\n4 5\n")
    with pytest.raises(FsI2PError, match="at least 3 numbers.*'4 5'"):
        read_cloud(tmp_path / "short.xyz")


# --------------------------------------------------------------------------------------------------------------------
# Validation


def test_nan_inf_and_empty_clouds_are_errors(tmp_path):
    bad = XYZ.copy()
    bad[3, 1] = np.nan
    bad[7] = [np.inf, 0, 0]
    bad[9, 2] = -np.inf
    np.save(tmp_path / "bad.npy", bad)
    with pytest.raises(FsI2PError, match=r"3 of 37 points have NaN or inf"):
        read_cloud(tmp_path / "bad.npy")
    write_ply(tmp_path / "bad.ply", bad, "binary_big_endian", "double")
    with pytest.raises(FsI2PError, match=r"3 of 37 points"):
        read_cloud(tmp_path / "bad.ply")
    with pytest.raises(FsI2PError, match="1 of 1 points"):
        check_cloud(np.array([[1e300, 0.0, 0.0]]))  # beyond float32: inf
    np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))
    (tmp_path / "empty.xyz").write_text("# nothing\n")
    for name in ("empty.npy", "empty.xyz"):
        with pytest.raises(FsI2PError, match="no points"):
            read_cloud(tmp_path / name)
    with pytest.raises(FsI2PError, match=r"\(N, 3\)"):
        check_cloud(np.zeros((5, 2)))


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(FsI2PError, match="file not found"):
        read_cloud(tmp_path / "nope.ply")
    (tmp_path / "c.obj").write_text("v 1 2 3\n")
    with pytest.raises(FsI2PError, match=r"unknown cloud format '\.obj'.*\.ply"):
        read_cloud(tmp_path / "c.obj")
    (tmp_path / "fake.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(FsI2PError, match="not a PLY file"):
        read_cloud(tmp_path / "fake.ply")
    (tmp_path / "fake.pcd").write_bytes(b"\x00\x01garbage")
    with pytest.raises(FsI2PError, match="not a PCD file"):
        read_cloud(tmp_path / "fake.pcd")
