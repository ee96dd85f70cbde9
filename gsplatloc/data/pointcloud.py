"""Point clouds as initial Gaussians (``gsplatloc build-map SCENE --init-points CLOUD``).

:func:`read_point_cloud` reads

- PLY (``.ply``), ascii or binary (either endianness), through plyfile: a ``vertex``
  element with ``x y z`` (any numeric type) and optionally colours as ``red green blue``
  (also ``r g b`` or ``diffuse_red ...``; integer types are read as 8-bit, 16-bit values
  are scaled by 1/257, floats in [0, 1] by 255) or, for a 3DGS map, the SH DC terms
  ``f_dc_0..2`` (colour = 0.5 + 0.28209 f_dc);
- PCD (``.pcd``, the Point Cloud Library format), ``DATA ascii``, ``binary`` or
  ``binary_compressed`` (LZF), with ``x y z`` and optionally ``rgb`` / ``rgba`` packed
  as 0x00RRGGBB in a 4-byte float or unsigned field (PCL's convention), or separate
  ``r g b`` / ``red green blue`` fields.

Points with a non-finite coordinate (a LiDAR's no-return) are dropped and counted in the
log; clouds without colour get a uniform grey (128). Anything else (an unknown
extension, a missing ``x y z``, a truncated or corrupt file, no finite point) is a
one-line :class:`~gsplatloc.errors.SceneError` naming the file.

The cloud must be in the scene's world frame and units (e.g. a LiDAR map registered to
the scene's poses); nothing here transforms it.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import SceneError
from ..util.constants import SH_C0

log = logging.getLogger(__name__)

DEFAULT_GREY = 128

__all__ = ["read_point_cloud", "write_ply_points", "write_pcd_points", "lzf_decompress"]


def read_point_cloud(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a .ply or .pcd cloud -> (points [P,3] float64, colours [P,3] uint8)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: point cloud not found")
    ext = path.suffix.lower()
    if ext == ".ply":
        pts, cols = _read_ply(path)
    elif ext == ".pcd":
        pts, cols = _read_pcd(path)
    else:
        raise SceneError(f"{path}: unsupported point cloud format {ext or '(no extension)'!r} "
                         "(supported: .ply, .pcd; convert e.g. LAS with PDAL or CloudCompare)")
    return _finish(path, pts, cols)


def _finish(path: Path, pts: np.ndarray, cols: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if cols is None:
        cols = np.full((len(pts), 3), DEFAULT_GREY, np.uint8)
    cols = np.asarray(cols, dtype=np.uint8).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    if not ok.all():
        log.info("%s: dropped %d points with non-finite coordinates", path, int((~ok).sum()))
        pts, cols = pts[ok], cols[ok]
    if len(pts) == 0:
        raise SceneError(f"{path}: the point cloud has no (finite) points")
    return np.ascontiguousarray(pts), np.ascontiguousarray(cols)


def _to_uint8(values: np.ndarray) -> np.ndarray:
    """One colour channel of any numeric type -> uint8."""
    v = np.asarray(values)
    if v.dtype == np.uint8:
        return v
    if np.issubdtype(v.dtype, np.floating):
        finite = v[np.isfinite(v)]
        scale = 255.0 if finite.size == 0 or float(finite.max()) <= 1.0 else 1.0
        return np.clip(np.nan_to_num(v.astype(np.float64) * scale).round(), 0, 255).astype(np.uint8)
    if v.dtype.itemsize >= 2 and v.size and int(v.max()) > 255:
        return np.clip(np.round(v.astype(np.float64) / 257.0), 0, 255).astype(np.uint8)
    return np.clip(v, 0, 255).astype(np.uint8)


_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


# --------------------------------------------------------------------------- PLY


def _read_ply(path: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    from plyfile import PlyData

    with open(path, "rb") as fh:
        if fh.read(3) != b"ply":
            raise SceneError(f"{path}: not a PLY file (no 'ply' magic line)")
    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises PlyHeaderParseError, PlyElementParseError, ValueError...
        msg = " ".join(str(e).split())[:200]
        raise SceneError(f"{path}: corrupt or truncated PLY ({type(e).__name__}: {msg})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise SceneError(f"{path}: PLY has no 'vertex' element (elements: {', '.join(names) or 'none'})")
    v = ply["vertex"].data
    fields = v.dtype.names or ()
    missing = [k for k in ("x", "y", "z") if k not in fields]
    if missing:
        raise SceneError(f"{path}: PLY vertices lack {'/'.join(missing)} (fields: {', '.join(fields)})")
    pts = np.stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
    cols = None
    for trio in _COLOUR_NAMES:
        if all(k in fields for k in trio):
            cols = np.stack([_to_uint8(v[k]) for k in trio], axis=1)
            break
    else:
        if all(f"f_dc_{i}" in fields for i in range(3)):  # a 3DGS PLY
            dc = np.stack([np.asarray(v[f"f_dc_{i}"], np.float64) for i in range(3)], axis=1)
            cols = np.clip(np.nan_to_num((0.5 + SH_C0 * dc) * 255.0).round(), 0, 255).astype(np.uint8)
    return pts, cols


def write_ply_points(path, points: np.ndarray, colors: Optional[np.ndarray] = None, binary: bool = True) -> Path:
    """Write points [P,3] (float32 x y z) and optional colours [P,3] uint8 as a PLY."""
    from plyfile import PlyData, PlyElement

    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(pts), dtype=fields)
    for i, k in enumerate("xyz"):
        data[k] = pts[:, i]
    if colors is not None:
        cols = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if len(cols) != len(pts):
            raise SceneError(f"{path}: {len(pts)} points but {len(cols)} colours")
        for i, k in enumerate(("red", "green", "blue")):
            data[k] = cols[:, i]
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(data, "vertex")], text=not binary).write(str(path))
    return path


# --------------------------------------------------------------------------- PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PCD_MAX_HEADER = 64 * 1024


def _parse_pcd_header(path: Path, raw: bytes) -> tuple[dict, int]:
    """PCD header -> (fields dict, byte offset of the data)."""
    hdr: dict = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 or end > _PCD_MAX_HEADER:
            raise SceneError(f"{path}: truncated or invalid PCD header (no DATA line)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        hdr[key.upper()] = vals
        if key.upper() == "DATA":
            break
    if "FIELDS" not in hdr:
        raise SceneError(f"{path}: not a PCD file (no FIELDS line in the header)")
    return hdr, pos


def _pcd_dtype(path: Path, hdr: dict) -> tuple[np.dtype, list[str], list[int]]:
    names = hdr["FIELDS"]
    n = len(names)
    try:
        sizes = [int(s) for s in hdr.get("SIZE", [])]
        types = [t.upper() for t in hdr.get("TYPE", [])]
        counts = [int(c) for c in hdr.get("COUNT", ["1"] * n)]
    except ValueError:
        raise SceneError(f"{path}: malformed PCD header (SIZE / COUNT must be integers)") from None
    if not (len(sizes) == len(types) == len(counts) == n):
        raise SceneError(f"{path}: malformed PCD header ({n} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, "
                         f"{len(counts)} COUNT entries)")
    fmt = []
    seen: dict[str, int] = {}
    for name, s, t, c in zip(names, sizes, types, counts):
        code = _PCD_TYPES.get((t, s))
        if code is None or c < 1:
            raise SceneError(f"{path}: unsupported PCD field {name!r} (TYPE {t} SIZE {s} COUNT {c})")
        key = name if name not in seen else f"{name}__{seen[name]}"  # PCL pads with repeated "_" fields
        seen[name] = seen.get(name, 0) + 1
        fmt.append((key, "<" + code, (c,)) if c > 1 else (key, "<" + code))
    return np.dtype(fmt), [f[0] for f in fmt], counts


def _read_pcd(path: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    raw = path.read_bytes()
    hdr, offset = _parse_pcd_header(path, raw)
    dtype, keys, counts = _pcd_dtype(path, hdr)
    try:
        if "POINTS" in hdr:
            npts = int(hdr["POINTS"][0])
        else:
            npts = int(hdr.get("WIDTH", ["0"])[0]) * int(hdr.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError):
        raise SceneError(f"{path}: malformed PCD header (POINTS / WIDTH / HEIGHT)") from None
    if npts < 0:
        raise SceneError(f"{path}: malformed PCD header (POINTS {npts})")
    mode = (hdr["DATA"] or ["?"])[0].lower()
    body = raw[offset:]
    if mode == "ascii":
        data = _pcd_ascii(path, body, dtype, keys, counts, npts)
    elif mode == "binary":
        need = npts * dtype.itemsize
        if len(body) < need:
            raise SceneError(f"{path}: truncated PCD (binary data: {len(body)} bytes, {npts} points need {need})")
        data = np.frombuffer(body, dtype=dtype, count=npts)
    elif mode == "binary_compressed":
        data = _pcd_compressed(path, body, dtype, keys, npts)
    else:
        raise SceneError(f"{path}: unsupported PCD DATA {mode!r} (ascii, binary or binary_compressed)")
    fields = set(keys)
    missing = [k for k in ("x", "y", "z") if k not in fields]
    if missing:
        raise SceneError(f"{path}: PCD lacks field(s) {'/'.join(missing)} (FIELDS: {' '.join(hdr['FIELDS'])})")
    pts = np.stack([np.asarray(data[k], dtype=np.float64).reshape(npts, -1)[:, 0] for k in ("x", "y", "z")], axis=1)
    cols = None
    for packed in ("rgb", "rgba"):
        if packed in fields:
            col = np.ascontiguousarray(np.asarray(data[packed]).reshape(npts, -1)[:, 0])
            if col.dtype.itemsize != 4:
                raise SceneError(f"{path}: PCD field {packed!r} must have SIZE 4 (packed 0x00RRGGBB)")
            if col.dtype.kind == "f" and col.size and np.all(np.isfinite(col)) and np.all(col == np.round(col)) \
                    and col.max() >= 1.0:
                bits = col.astype(np.float64).astype(np.uint32)  # the packed integer written as a number
            else:
                bits = col.view(np.uint32)  # PCL: the float whose bits are 0x00RRGGBB
            cols = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)
            break
    else:
        for trio in _COLOUR_NAMES:
            if all(k in fields for k in trio):
                cols = np.stack([_to_uint8(np.asarray(data[k]).reshape(npts, -1)[:, 0]) for k in trio], axis=1)
                break
    return pts, cols


def _pcd_ascii(path: Path, body: bytes, dtype: np.dtype, keys: list[str], counts: list[int], npts: int) -> np.ndarray:
    per_point = sum(counts)
    text = body.decode("ascii", errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < npts:
        raise SceneError(f"{path}: truncated PCD ({len(lines)} data lines, header says {npts} points)")
    lines = lines[:npts]
    tokens = " ".join(lines).split()
    if len(tokens) != npts * per_point:
        bad = next((i for i, ln in enumerate(lines) if len(ln.split()) != per_point), None)
        raise SceneError(f"{path}: malformed PCD data line {bad + 1 if bad is not None else '?'} "
                         f"(expected {per_point} values per point)")
    out = np.empty(npts, dtype=dtype)
    col = 0
    try:
        for key, c in zip(keys, counts):
            ft = dtype.fields[key][0]
            base = ft.base if ft.shape else ft
            cols = [tokens[col + j::per_point] for j in range(c)]
            arr = np.array(cols, dtype=np.float64).T
            if base.kind != "f" and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
                raise ValueError(f"field {key!r} is not an integer")
            out[key] = arr.astype(base).reshape(out[key].shape)
            col += c
    except ValueError as e:
        raise SceneError(f"{path}: malformed PCD ascii data ({e})") from None
    return out


def _pcd_compressed(path: Path, body: bytes, dtype: np.dtype, keys: list[str], npts: int) -> np.ndarray:
    if len(body) < 8:
        raise SceneError(f"{path}: truncated PCD (binary_compressed size header missing)")
    csize, usize = np.frombuffer(body[:8], dtype="<u4")
    csize, usize = int(csize), int(usize)
    if len(body) < 8 + csize:
        raise SceneError(f"{path}: truncated PCD (compressed data: {len(body) - 8} bytes, header says {csize})")
    if usize != npts * dtype.itemsize:
        raise SceneError(f"{path}: corrupt PCD (uncompressed size {usize}, {npts} points need {npts * dtype.itemsize})")
    try:
        flat = lzf_decompress(body[8:8 + csize], usize)
    except ValueError as e:
        raise SceneError(f"{path}: corrupt PCD compressed data ({e})") from None
    # binary_compressed stores the fields one after the other (all x, then all y, ...)
    out = np.empty(npts, dtype=dtype)
    pos = 0
    for key in keys:
        ft = dtype.fields[key][0]
        n = npts * ft.itemsize
        out[key] = np.frombuffer(flat, dtype=ft.base, count=npts * max(1, int(np.prod(ft.shape))),
                                 offset=pos).reshape(out[key].shape)
        pos += n
    return out


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress LZF (liblzf's format, used by PCD binary_compressed) into ``out_len`` bytes.

    ``ValueError`` on a corrupt stream (a back reference before the start, a run past
    either end, or a size other than ``out_len``).
    """
    src = memoryview(bytes(data))
    out = bytearray(out_len)
    ip = op = 0
    n = len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n or op + length > out_len:
                raise ValueError("literal run past the end")
            out[op:op + length] = src[ip:ip + length]
            ip += length
            op += length
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise ValueError("truncated back reference")
                length += src[ip]
                ip += 1
            if ip >= n:
                raise ValueError("truncated back reference")
            ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > out_len:
                raise ValueError("back reference out of range")
            if ref + length <= op:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlapping copy repeats the last (op - ref) bytes
                for k in range(length):
                    out[op + k] = out[ref + k]
            op += length
    if op != out_len:
        raise ValueError(f"decompressed {op} bytes, expected {out_len}")
    return bytes(out)


def write_pcd_points(path, points: np.ndarray, colors: Optional[np.ndarray] = None, data: str = "binary") -> Path:
    """Write points [P,3] (float32) and optional colours (packed ``rgb`` float) as a PCD.

    ``data``: "ascii" or "binary" (tests and tools; compressed PCDs are read, not written).
    """
    path = Path(path)
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields.append(("rgb", "<f4"))
    arr = np.empty(len(pts), dtype=fields)
    for i, k in enumerate("xyz"):
        arr[k] = pts[:, i]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint32).reshape(-1, 3)
        arr["rgb"] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)
    n = len(fields)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(['4'] * n)}\nTYPE {' '.join(['F'] * n)}\n"
        f"COUNT {' '.join(['1'] * n)}\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(pts)}\nDATA {data}\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    if data == "ascii":
        rows = []
        for rec in arr:
            vals = [repr(float(rec[k])) for k in "xyz"]
            if colors is not None:
                vals.append(repr(float(np.float32(rec["rgb"]))))
            rows.append(" ".join(vals))
        path.write_text(header + "\n".join(rows) + "\n")
    elif data == "binary":
        path.write_bytes(header.encode("ascii") + arr.tobytes())
    else:
        raise SceneError(f"write_pcd_points: data must be 'ascii' or 'binary', got {data!r}")
    return path
