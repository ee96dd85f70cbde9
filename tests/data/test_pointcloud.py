"""read_point_cloud: PLY (ascii / binary, with or without colour, 3DGS) and PCD (ascii,
binary, binary_compressed); bad files give one-line SceneErrors naming the file."""
from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from gsplatloc.errors import SceneError
from gsplatloc.data.pointcloud import (
    DEFAULT_GREY, lzf_decompress, read_point_cloud, write_pcd_points, write_ply_points,
)
from helpers import one_line_error

RNG = np.random.default_rng(7)
PTS = RNG.normal(size=(500, 3)) * np.array([2.0, 1.0, 0.5]) + np.array([1.0, -3.0, 10.0])
COLS = RNG.integers(0, 256, size=(500, 3)).astype(np.uint8)




@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_colour", [True, False])
def test_ply_roundtrip(tmp_path, binary, with_colour):
    path = write_ply_points(tmp_path / "c.ply", PTS, COLS if with_colour else None, binary=binary)
    assert path.read_bytes()[:3] == b"ply"
    pts, cols = read_point_cloud(path)
    assert pts.dtype == np.float64 and pts.shape == PTS.shape and cols.dtype == np.uint8
    assert np.allclose(pts, PTS.astype(np.float32), atol=0)
    if with_colour:
        assert np.array_equal(cols, COLS)
    else:
        assert np.all(cols == DEFAULT_GREY)


def test_ply_other_layouts(tmp_path):
    # doubles, big-endian, float colours in [0,1], extra properties and a face element
    v = np.empty(4, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("intensity", ">f4"),
                           ("red", ">f4"), ("green", ">f4"), ("blue", ">f4")])
    v["x"], v["y"], v["z"] = [0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11.5]
    v["red"], v["green"], v["blue"] = [1.0, 0.0, 0.5, 0.2], [0, 1, 0, 0], [0, 0, 1, 0]
    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(faces, "face")], byte_order=">").write(
        str(tmp_path / "d.ply"))
    pts, cols = read_point_cloud(tmp_path / "d.ply")
    assert np.allclose(pts[:, 2], [8, 9, 10, 11.5])
    assert cols.tolist() == [[255, 0, 0], [0, 255, 0], [128, 0, 255], [51, 0, 0]]
    # a 3DGS map PLY: colours from the SH DC terms; a NaN point is dropped
    g = np.zeros(3, dtype=[(k, "f4") for k in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity")])
    g["x"] = [0.0, np.nan, 1.0]
    g["f_dc_0"] = [0.0, 0.0, 1.7724539]  # 0.5 + C0 * dc = 1.0
    PlyData([PlyElement.describe(g, "vertex")]).write(str(tmp_path / "g.ply"))
    pts, cols = read_point_cloud(tmp_path / "g.ply")
    assert len(pts) == 2 and cols.tolist() == [[128, 128, 128], [255, 128, 128]]
    # 16-bit colours
    u = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u2"), ("green", "u2"), ("blue", "u2")])
    u["red"] = [65535, 257 * 10]
    PlyData([PlyElement.describe(u, "vertex")]).write(str(tmp_path / "u.ply"))
    assert read_point_cloud(tmp_path / "u.ply")[1][:, 0].tolist() == [255, 10]


@pytest.mark.parametrize("data", ["ascii", "binary"])
@pytest.mark.parametrize("with_colour", [True, False])
def test_pcd_roundtrip(tmp_path, data, with_colour):
    path = write_pcd_points(tmp_path / "c.pcd", PTS, COLS if with_colour else None, data=data)
    pts, cols = read_point_cloud(path)
    assert np.allclose(pts, PTS.astype(np.float32), atol=0)
    if with_colour:
        assert np.array_equal(cols, COLS)
    else:
        assert np.all(cols == DEFAULT_GREY)


def _pcd_header(fields, sizes, types, counts, n, data):
    return (f"# .PCD v.7\nVERSION .7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def _lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (the decoder's simplest input)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_pcd_layouts(tmp_path):
    n = 5
    pts = np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 4
    # binary with an rgba uint field, a padding field of COUNT 3, doubles for z... (x y z as f4 here)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<f4", (3,)), ("rgba", "<u4"),
                             ("intensity", "<u2")])
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["rgba"] = (255 << 24) | (10 << 16) | (20 << 8) | 30
    hdr = _pcd_header(["x", "y", "z", "_", "rgba", "intensity"], [4, 4, 4, 4, 4, 2], ["F", "F", "F", "F", "U", "U"],
                      [1, 1, 1, 3, 1, 1], n, "binary")
    (tmp_path / "a.pcd").write_bytes(hdr + rec.tobytes())
    got, cols = read_point_cloud(tmp_path / "a.pcd")
    assert np.allclose(got, pts) and cols.tolist() == [[10, 20, 30]] * n
    # binary_compressed: fields stored one after the other, LZF
    soa = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k in rec.dtype.names)
    comp = _lzf_literals(soa)
    hdr = hdr.replace(b"DATA binary", b"DATA binary_compressed")
    (tmp_path / "c.pcd").write_bytes(hdr + np.array([len(comp), len(soa)], "<u4").tobytes() + comp)
    got, cols = read_point_cloud(tmp_path / "c.pcd")
    assert np.allclose(got, pts) and cols.tolist() == [[10, 20, 30]] * n
    # ascii with separate integer r g b fields and a NaN point (dropped)
    lines = ["1 2 3 255 0 7", "nan nan nan 0 0 0", "4 5 6 1 2 3"]
    hdr = _pcd_header(["x", "y", "z", "r", "g", "b"], [4, 4, 4, 1, 1, 1], ["F", "F", "F", "U", "U", "U"],
                      [1] * 6, 3, "ascii")
    (tmp_path / "r.pcd").write_bytes(hdr + ("\n".join(lines) + "\n").encode())
    got, cols = read_point_cloud(tmp_path / "r.pcd")
    assert got.tolist() == [[1, 2, 3], [4, 5, 6]] and cols.tolist() == [[255, 0, 7], [1, 2, 3]]
    # ascii rgb written as the packed integer value
    hdr = _pcd_header(["x", "y", "z", "rgb"], [4, 4, 4, 4], ["F", "F", "F", "F"], [1] * 4, 1, "ascii")
    (tmp_path / "i.pcd").write_bytes(hdr + f"0 0 1 {(1 << 16) | (2 << 8) | 3}\n".encode())
    assert read_point_cloud(tmp_path / "i.pcd")[1].tolist() == [[1, 2, 3]]


def test_lzf_back_references():
    # "abcabcabcabc" + "xyz": a literal run then a back reference of length 9 at distance 3
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 9 - 2 - 7, 2]) + bytes([2]) + b"xyz"
    assert lzf_decompress(stream, 15) == b"abcabcabcabcxyz"
    with pytest.raises(ValueError):
        lzf_decompress(bytes([(1 << 5) | 0, 5]), 3)  # reference before the start
    with pytest.raises(ValueError):
        lzf_decompress(bytes([4]) + b"ab", 5)  # literal run past the end


def test_bad_files(tmp_path):
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "nowhere.ply")
    one_line_error(e, "nowhere.ply", "not found")
    (tmp_path / "c.las").write_bytes(b"LASF")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "c.las")
    one_line_error(e, "c.las", "unsupported point cloud format")
    # truncated binary PLY
    raw = write_ply_points(tmp_path / "t.ply", PTS, COLS).read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "t.ply")
    one_line_error(e, "t.ply", "PLY")
    # not a PLY at all / garbage header / no vertices / no x y z
    (tmp_path / "n.ply").write_bytes(b"hello world\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "n.ply")
    one_line_error(e, "n.ply", "not a PLY")
    (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float\nend_header\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "h.ply")
    one_line_error(e, "h.ply", "corrupt or truncated PLY")
    f = np.zeros(2, dtype=[("a", "f4"), ("b", "f4")])
    PlyData([PlyElement.describe(f, "point")]).write(str(tmp_path / "p.ply"))
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "p.ply")
    one_line_error(e, "p.ply", "no 'vertex' element")
    PlyData([PlyElement.describe(f, "vertex")]).write(str(tmp_path / "q.ply"))
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "q.ply")
    one_line_error(e, "q.ply", "lack x/y/z")
    e0 = np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(e0, "vertex")]).write(str(tmp_path / "e.ply"))
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "e.ply")
    one_line_error(e, "e.ply", "no (finite) points")
    # PCD: truncated binary and ascii, a malformed line, a bad header, missing z, unknown DATA
    raw = write_pcd_points(tmp_path / "b.pcd", PTS, COLS, data="binary").read_bytes()
    (tmp_path / "b.pcd").write_bytes(raw[:-7])
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "b.pcd")
    one_line_error(e, "b.pcd", "truncated PCD")
    txt = write_pcd_points(tmp_path / "a.pcd", PTS, COLS, data="ascii").read_text().splitlines()
    (tmp_path / "a.pcd").write_text("\n".join(txt[:-3]) + "\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "a.pcd")
    one_line_error(e, "a.pcd", "truncated PCD")
    txt[-2] = "1 2"
    (tmp_path / "m.pcd").write_text("\n".join(txt) + "\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "m.pcd")
    one_line_error(e, "m.pcd", "malformed PCD data line")
    (tmp_path / "x.pcd").write_bytes(b"VERSION .7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "x.pcd")
    one_line_error(e, "x.pcd", "malformed PCD header")
    (tmp_path / "z.pcd").write_bytes(_pcd_header(["x", "y"], [4, 4], ["F", "F"], [1, 1], 1, "ascii") + b"1 2\n")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "z.pcd")
    one_line_error(e, "z.pcd", "lacks field(s) z")
    (tmp_path / "d.pcd").write_bytes(_pcd_header(["x", "y", "z"], [4] * 3, ["F"] * 3, [1] * 3, 1, "zip") + b"\0" * 12)
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "d.pcd")
    one_line_error(e, "d.pcd", "unsupported PCD DATA")
    (tmp_path / "g.pcd").write_bytes(b"\x00\x01garbage without newline")
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "g.pcd")
    one_line_error(e, "g.pcd", "PCD")
    # corrupt compressed stream
    hdr = _pcd_header(["x", "y", "z"], [4] * 3, ["F"] * 3, [1] * 3, 2, "binary_compressed")
    (tmp_path / "k.pcd").write_bytes(hdr + np.array([3, 24], "<u4").tobytes() + bytes([(1 << 5), 9, 0]))
    with pytest.raises(SceneError) as e:
        read_point_cloud(tmp_path / "k.pcd")
    one_line_error(e, "k.pcd", "corrupt PCD compressed data")
