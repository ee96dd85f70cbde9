"""The Feature-3DGS map: Gaussians with colour (SH) and an XFeat descriptor each.

Parameters are stored as in 3DGS (log-scales, opacity logits, SH coefficients), so the
map file is a standard 3DGS PLY that any viewer opens, plus ``feat_0 .. feat_{D-1}``
(docs/formats.md). ``MAP/map.json`` records the format version, descriptor, size,
units, scene and training figures. Both files are written to temporary names and renamed.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from ..errors import MapError
from ..render.sh import num_sh_bases
from ..util import atomic_path, dumps_json
from ..util.constants import SH_C0
from .landmarks import LANDMARKS_FILE, Landmarks

#: version of the map files written here; older versions load (see ``_MIGRATIONS``),
#: newer ones are refused with a message naming both (docs/formats.md)
FORMAT_VERSION = 2
#: version -> function upgrading a map.json dict of that version to the next one.
#: 1 -> 2: version 2 added the optional landmarks file; a version-1 map has none and
#: Coarse matches against the Gaussians, as it always did.
_MIGRATIONS: dict = {1: lambda meta: meta}


def check_format_version(meta: dict, where: Path) -> dict:
    """``meta`` (a map.json) upgraded to :data:`FORMAT_VERSION`; MapError for a newer
    or invalid version. A map.json without the key is version 1 (the first release)."""
    ver = meta.get("format_version", 1)
    if isinstance(ver, bool) or not isinstance(ver, int) or ver < 1:
        raise MapError(f"{where}: invalid format_version {ver!r} (expected an integer >= 1)")
    if ver > FORMAT_VERSION:
        raise MapError(f"{where}: map format version {ver} is newer than this gsplatloc reads "
                       f"(version {FORMAT_VERSION}); upgrade gsplatloc or rebuild the map")
    while ver < FORMAT_VERSION:
        meta = _MIGRATIONS[ver](dict(meta))
        ver += 1
        meta["format_version"] = ver
    return {**meta, "format_version": ver}


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Colours [...,3] in [0,1] -> degree-0 SH coefficients (3DGS convention)."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    return dc * SH_C0 + 0.5


@dataclass
class GaussianMap:
    """Gaussian parameters (all tensors on one device).

    means [N,3]; quats [N,4] (w,x,y,z, unnormalised); log_scales [N,3];
    opacity_logits [N]; sh [N,(d+1)^2,3] SH coefficients (sh[:,0] is the DC term);
    features [N,D] XFeat-space descriptors (not normalised; cosine matching).
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor
    features: torch.Tensor
    meta: dict = field(default_factory=dict)
    landmarks: Optional["Landmarks"] = None  # matchable points for Coarse (landmarks.py)

    # ------------------------------------------------------------------ basics
    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "log_scales": (self.log_scales, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (t, shape) in shapes.items():
            if tuple(t.shape) != shape:
                raise MapError(f"GaussianMap.{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise MapError(f"GaussianMap.sh has shape {tuple(self.sh.shape)}, expected [N,(d+1)^2,3]")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise MapError(f"GaussianMap.features has shape {tuple(self.features.shape)}, expected [N,D]")
        d = math.isqrt(self.sh.shape[1]) - 1
        if (d + 1) ** 2 != self.sh.shape[1]:
            raise MapError(f"GaussianMap.sh has {self.sh.shape[1]} coefficients, not a square")

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return math.isqrt(self.sh.shape[1]) - 1

    @property
    def render_side(self) -> Optional[int]:
        """Longer side (px) of the training renders, from map.json (None when unrecorded);
        maps written before 1.0 record it as ``training.max_side``."""
        training = self.meta.get("training", {}) or {}
        side = training.get("render_side", training.get("max_side"))
        return None if side is None else int(side)

    @property
    def descriptor_dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def scales(self) -> torch.Tensor:
        return self.log_scales.exp()

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def rgb(self) -> torch.Tensor:
        """View-independent colour [N,3] (DC term only)."""
        return sh_dc_to_rgb(self.sh[:, 0]).clamp(0, 1)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {
            "means": self.means, "quats": self.quats, "log_scales": self.log_scales,
            "opacity_logits": self.opacity_logits, "sh": self.sh, "features": self.features,
        }

    def to(self, device: Union[str, torch.device]) -> "GaussianMap":
        lm = self.landmarks.to(device) if self.landmarks is not None else None
        return GaussianMap(**{k: v.to(device) for k, v in self.tensors().items()}, meta=dict(self.meta), landmarks=lm)

    def detach(self) -> "GaussianMap":
        return GaussianMap(**{k: v.detach().clone() for k, v in self.tensors().items()}, meta=dict(self.meta),
                           landmarks=self.landmarks)

    def render(self, viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int,
               features: bool = False, **kwargs):
        """Render this map at a world-to-camera ``viewmat`` [4,4] with ``K`` [3,3].

        Returns ``gsplatloc.render.RenderOutput`` (rgb [H,W,3], depth, alpha, features
        [H,W,D] when ``features``). Extra keyword arguments go to ``rasterize``.
        """
        from ..render import rasterize

        return rasterize(
            self.means, self.quats, self.scales, self.opacities, self.sh,
            viewmat.to(self.means), K.to(self.means), width, height,
            features=self.features if features else None, sh_degree=self.sh_degree, **kwargs,
        )

    # ------------------------------------------------------------------ construction
    @staticmethod
    def from_points(
        points: np.ndarray, colors: np.ndarray, sh_degree: int = 3, descriptor_dim: int = 64,
        init_opacity: float = 0.1, features: Optional[np.ndarray] = None, device: str = "cpu",
    ) -> "GaussianMap":
        """Isotropic Gaussians at points [P,3] with colours [P,3] uint8.

        Scales: the mean distance to the 3 nearest neighbours (as 3DGS).
        """
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) < 4:
            raise MapError(f"need at least 4 initial points to build a map, got {len(pts)}")
        dist, _ = cKDTree(pts).query(pts, k=4)
        d = np.sqrt(np.mean(dist[:, 1:] ** 2, axis=1))
        d = np.clip(d, 1e-7, None)
        n = len(pts)
        rgb = torch.as_tensor(np.asarray(colors, np.float32).reshape(-1, 3) / 255.0)
        sh = torch.zeros(n, num_sh_bases(sh_degree), 3)
        sh[:, 0] = rgb_to_sh_dc(rgb)
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1
        feats = torch.zeros(n, descriptor_dim) if features is None else torch.as_tensor(features, dtype=torch.float32)
        logit = math.log(init_opacity / (1 - init_opacity))
        gm = GaussianMap(
            means=torch.as_tensor(pts, dtype=torch.float32),
            quats=quats,
            log_scales=torch.as_tensor(np.log(d), dtype=torch.float32)[:, None].repeat(1, 3),
            opacity_logits=torch.full((n,), logit),
            sh=sh,
            features=feats,
        )
        return gm.to(device)

    # ------------------------------------------------------------------ files
    def save(self, path: Union[str, Path]) -> Path:
        """Write ``path/map.ply`` and ``path/map.json`` (temporary files, then rename)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        if self.landmarks is not None:
            self.landmarks.save(path)
            self.meta["landmarks"] = {**self.meta.get("landmarks", {}), **self.landmarks.meta,
                                      "file": LANDMARKS_FILE, "count": len(self.landmarks)}
        elif (path / LANDMARKS_FILE).exists():  # an older build's landmarks must not outlive it
            (path / LANDMARKS_FILE).unlink()
            self.meta.pop("landmarks", None)
        # both files are renamed only after both were written (json first, then ply)
        with atomic_path(path / "map.ply") as tmp_ply, atomic_path(path / "map.json") as tmp_js:
            _write_ply(self, tmp_ply)
            meta = {
                "format_version": FORMAT_VERSION,
                "descriptor": self.meta.get("descriptor", "xfeat"),
                "descriptor_dim": self.descriptor_dim,
                "num_gaussians": len(self),
                "sh_degree": self.sh_degree,
                "units": self.meta.get("units", "unknown"),
                "scene": self.meta.get("scene", ""),
                "training": self.meta.get("training", {}),
            }
            meta.update({k: v for k, v in self.meta.items() if k not in meta})
            tmp_js.write_text(dumps_json(meta))
        return path

    @staticmethod
    def load(path: Union[str, Path], device: str = "cpu", expected_dim: Optional[int] = 64) -> "GaussianMap":
        """Read a map folder (or a map.ply). Clear ``MapError`` on missing, truncated,
        corrupt or mismatched files."""
        path = Path(path)
        if path.is_dir():
            ply, js = path / "map.ply", path / "map.json"
        else:
            ply, js = path, path.with_name("map.json")
        if not ply.is_file():
            raise MapError(f"{ply}: map file not found (build one with `gsplatloc build-map`)")
        meta = {}
        if js.is_file():
            try:
                meta = json.loads(js.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise MapError(f"{js}: corrupt map.json ({e})") from None
            if not isinstance(meta, dict):
                raise MapError(f"{js}: corrupt map.json (not an object)")
            meta = check_format_version(meta, js)
        gm = _read_ply(ply)
        n_json = meta.get("num_gaussians")
        if n_json is not None and int(n_json) != len(gm):
            raise MapError(f"{ply}: holds {len(gm)} Gaussians but map.json says {n_json} (files from different builds?)")
        dim_json = meta.get("descriptor_dim")
        if dim_json is not None and int(dim_json) != gm.descriptor_dim:
            raise MapError(f"{ply}: has {gm.descriptor_dim}-D features but map.json says {dim_json}")
        if expected_dim is not None and gm.descriptor_dim != expected_dim:
            raise MapError(
                f"{ply}: descriptor dimension {gm.descriptor_dim} does not match XFeat's {expected_dim} "
                "(not a gsplatloc map, or built with another descriptor)"
            )
        gm.meta = meta
        if path.is_dir():
            gm.landmarks = Landmarks.load(path)
            n_lm = meta.get("landmarks", {}).get("count")
            if gm.landmarks is not None and n_lm is not None and int(n_lm) != len(gm.landmarks):
                raise MapError(f"{path / LANDMARKS_FILE}: holds {len(gm.landmarks)} landmarks but map.json says {n_lm}")
        return gm.to(device)


# ---------------------------------------------------------------------- PLY


def _ply_fields(n_rest: int, dim: int) -> list[str]:
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(n_rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        + [f"feat_{i}" for i in range(dim)]
    )


def _write_ply(gm: GaussianMap, path: Path) -> None:
    from plyfile import PlyData, PlyElement

    n = len(gm)
    sh = gm.sh.detach().float().cpu()
    rest = sh[:, 1:].transpose(1, 2).reshape(n, -1)  # 3DGS order: all R coeffs, then G, then B
    cols = [
        gm.means.detach().float().cpu(), torch.zeros(n, 3), sh[:, 0], rest,
        gm.opacity_logits.detach().float().cpu()[:, None], gm.log_scales.detach().float().cpu(),
        gm.quats.detach().float().cpu(), gm.features.detach().float().cpu(),
    ]
    data = torch.cat(cols, dim=1).numpy().astype(np.float32)
    names = _ply_fields(rest.shape[1], gm.descriptor_dim)
    arr = np.empty(n, dtype=[(f, "f4") for f in names])
    for i, f in enumerate(names):
        arr[f] = data[:, i]
    PlyData([PlyElement.describe(arr, "vertex")], text=False).write(str(path))


def _read_ply(path: Path) -> GaussianMap:
    from plyfile import PlyData

    try:
        with open(path, "rb") as fh:
            ply = PlyData.read(fh)
        v = ply["vertex"]
        names = [p.name for p in v.properties]
        data = v.data
        n = len(data)
        # plyfile reads lazily from memory-mapped data on some paths: touch every column now
        cols = {f: np.asarray(data[f], dtype=np.float32) for f in names}
    except KeyError:
        raise MapError(f"{path}: not a Gaussian map (no 'vertex' element)") from None
    except Exception as e:  # plyfile raises assorted errors on truncated/corrupt input
        raise MapError(f"{path}: truncated or corrupt PLY ({type(e).__name__}: {e})") from None
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [f for f in need if f not in cols]
    if missing:
        raise MapError(f"{path}: not a 3DGS map, missing fields {missing}")
    n_rest = len([f for f in names if f.startswith("f_rest_")])
    dim = len([f for f in names if f.startswith("feat_")])
    if dim == 0:
        raise MapError(f"{path}: a plain 3DGS PLY without feat_* descriptors (not a gsplatloc map)")
    if n_rest % 3:
        raise MapError(f"{path}: {n_rest} f_rest_* fields is not a multiple of 3")
    k = n_rest // 3 + 1
    if math.isqrt(k) ** 2 != k:
        raise MapError(f"{path}: {n_rest} f_rest_* fields is not a valid SH degree")

    def stack(fields):
        try:
            return torch.from_numpy(np.stack([cols[f] for f in fields], axis=1))
        except KeyError as e:
            raise MapError(f"{path}: missing field {e}") from None

    means = stack(["x", "y", "z"])
    dc = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest = stack([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k - 1).transpose(1, 2) if n_rest else torch.zeros(n, 0, 3)
    sh = torch.cat([dc[:, None], rest], dim=1).contiguous()
    gm = GaussianMap(
        means=means,
        quats=stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
        log_scales=stack(["scale_0", "scale_1", "scale_2"]),
        opacity_logits=torch.from_numpy(cols["opacity"].copy()),
        sh=sh,
        features=stack([f"feat_{i}" for i in range(dim)]),
    )
    if n == 0:
        raise MapError(f"{path}: the map holds no Gaussians")
    for name, t in gm.tensors().items():
        if not torch.isfinite(t).all():
            raise MapError(f"{path}: non-finite values in {name}")
    return gm
